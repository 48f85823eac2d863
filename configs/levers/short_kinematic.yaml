# Lever study, short budget (1,200 steps at batch 4): kinematic action space, the paper's global intention prior.
action_space: kinematic
intention_prior: global
batch_size: 4
max_steps: 1200
warmup_steps: 60
eval_every: 300
checkpoint_every: 300
# the CPU profile's later levers off, as when the other short runs were made
leader_features: false
lane_features: false
finetune_steps: 0
