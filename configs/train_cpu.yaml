# CPU profile used by `make train` (niva train --profile cpu), the shipped models/niva_cpu.pt: a narrower NIVA
# with this project's levers (README "NIVA as a simulator"). Only these fields differ from niva_paper.yaml; it is
# the same as niva.model.config.CPU_PROFILE (tested).
action_space: kinematic
intention_prior: conditional
leader_features: true
lane_features: true
sample_noise: fresh
sample_safety_gap: 2.0
sample_gap_brake: 3.0
sample_road_guard: true
sample_rest_speed: 0.3
sample_lane_keep: 0.5
sample_gap_heading: 90.0
finetune_steps: 900
finetune_candidates: 8
finetune_lr: 0.0002
d_model: 32
n_heads: 2
n_temporal_layers: 2
n_map: 16
n_agent: 4
temporal_window: 10
fourier_features: 8
max_map_tokens: 256
max_agents: 24
batch_size: 4
lr: 0.002
min_lr: 2.0e-05
warmup_steps: 60
max_steps: 1600
checkpoint_every: 100
eval_every: 200
eval_scenarios: 24
log_every: 10
num_workers: 0
dropout: 0.0
amp: false
