# Controllability lever (issue 13): configs/levers/ctrl_split_fb.yaml (dead-intention restarts every 100 steps + 2
# free nats on the style KL) + the goal E-step (niva.model.goals) with weight 20: the open-loop log-likelihoods of
# the shipped model differ between intentions by a median 27 nats (best against second best, 8 validation
# scenes), so a goal density of a few nats needs that weight to decide the assignment.
# niva train --profile cpu --config configs/levers/ctrl_goal.yaml --out runs/ctrl_goal
intention_reset_every: 100
style_free_bits: 2.0
estep_goal_weight: 20.0
# trained with the CPU profile of the time: 300 closed-loop fine-tuning steps (the profile has 900 since 2026-12-20)
finetune_steps: 300
