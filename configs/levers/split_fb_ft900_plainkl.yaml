# Issue 12/13 candidate: split_fb_ft900.yaml (the issue-13 model's dead-intention restarts + 2 free nats on the
# style KL, with the CPU profile's 900 closed-loop fine-tuning steps), with the plain style KL in the fine-tuning
# stage - the free bits there made the style KL grow without bound (README, "Both minADE levers at once diverge").
# niva train --profile cpu --config configs/levers/split_fb_ft900_plainkl.yaml --out runs/split_fb_ft900_plainkl
intention_reset_every: 100
style_free_bits: 2.0
style_free_bits_in_finetune: false
finetune_steps: 900
