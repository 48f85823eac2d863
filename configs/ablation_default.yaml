# The ablation jobs' default model (models/niva_cpu_ablation.pt): the CPU profile with the fields the ablation
# specs pin (bench/ablations/*.yaml `train.config`: the gap braking, lane-keeping and red-light rules off, any agent
# a leader, the paper's E-step without lane-graph labels, 300 closed-loop fine-tuning steps), i.e. the shipped default of 2026-12-18 to 2026-12-20. The ablation tables'
# models all train this way.
# niva train --profile cpu --config configs/ablation_default.yaml --out checkpoints/niva_cpu_ablation
sample_gap_brake: 0.0
sample_lane_keep: 0.0
sample_gap_heading: 180.0
sample_red_light_brake: 0.0
intention_labels: none
estep_likelihood_weight: 1.0
estep_use_prior: false
estep_goal_weight: 0.0
finetune_steps: 300
