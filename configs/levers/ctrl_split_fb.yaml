# Controllability lever (issue 13): the shipped CPU profile + dead-intention restarts every 100 steps + 2 free
# nats on the style KL (niva train --profile cpu --config configs/levers/ctrl_split_fb.yaml)
intention_reset_every: 100
style_free_bits: 2.0
# trained with the CPU profile of the time: 300 closed-loop fine-tuning steps (the profile has 900 since 2026-12-20)
finetune_steps: 300
