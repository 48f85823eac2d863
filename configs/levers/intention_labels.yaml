# Issue 13 lever: the lane-graph weak labels for the intention (NivaConfig.intention_labels) on top of the CPU
# profile. The undecided (unlabelled) agents' E-step reads the conditional prior and the goal head only
# (estep_likelihood_weight 0, estep_use_prior, estep_goal_weight 1): q(z) = p(z | history, map, logged end pose).
# niva train --profile cpu --config configs/levers/intention_labels.yaml --out runs/labels --export runs/labels/niva_cpu.pt
intention_labels: lane_graph
estep_likelihood_weight: 0.0
estep_use_prior: true
estep_goal_weight: 1.0
