# Issue 12 candidate for the shipped CPU profile: the two levers that each lowered minADE, together - the issue-13
# model's dead-intention restarts + 2 free nats on the style KL (ctrl_split_fb.yaml: minADE 2.61) and 900
# closed-loop fine-tuning steps instead of 300 (the continuation row: 2.66).
# niva train --profile cpu --config configs/levers/split_fb_ft900.yaml --out runs/split_fb_ft900
intention_reset_every: 100
style_free_bits: 2.0
finetune_steps: 900
