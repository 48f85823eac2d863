# Controllability lever (issue 13): the shipped CPU profile + dead-intention restarts every 100 steps + 2 free
# nats on the style KL (niva train --profile cpu --config configs/levers/ctrl_split_fb.yaml)
intention_reset_every: 100
style_free_bits: 2.0
