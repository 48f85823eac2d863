# Issue 13 lever: the shipped CPU profile (weak intention labels, the undecided agents' E-step from the prior and
# the goal) with the goal's end speed (NivaConfig.goal_end_speed): the goal head's "stop" component is then told
# from slow straight drivers by how they end. One lever against the shipped model.
# niva train --profile cpu --config configs/levers/goal_end_speed.yaml --out runs/end_speed --export runs/end_speed/niva_cpu.pt --threads 2
intention_labels: lane_graph
estep_likelihood_weight: 0.0
estep_use_prior: true
estep_goal_weight: 1.0
goal_end_speed: true
