# The CPU profile as it was before the lever study (400 steps at batch 2, the paper's displacement actions and
# global intention prior, fixed noise): the starting point of the levers table.
action_space: displacement
intention_prior: global
sample_noise: fixed
batch_size: 2
max_steps: 400
warmup_steps: 40
eval_every: 100
checkpoint_every: 100
# the CPU profile's later levers off (the profile as it was)
leader_features: false
lane_features: false
finetune_steps: 0
sample_safety_gap: 0.0
sample_road_guard: false
