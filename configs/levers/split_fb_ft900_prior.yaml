# Issue 12/13 candidate: split_fb_ft900.yaml (the issue-13 model's dead-intention restarts + 2 free nats on the
# style KL, in both stages, with the CPU profile's 900 closed-loop fine-tuning steps), with the fine-tuning's guided
# rollouts driving with a style drawn from N(0, I) as sampling does, instead of each agent's style inferred from its
# log - the loop that made the style KL grow without bound there (README, "Both minADE levers at once diverge").
# niva train --profile cpu --config configs/levers/split_fb_ft900_prior.yaml --out runs/split_fb_ft900_prior
intention_reset_every: 100
style_free_bits: 2.0
finetune_steps: 900
finetune_style: prior
