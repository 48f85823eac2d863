# The ablation jobs' default model (models/niva_cpu_ablation.pt): the CPU profile with the sampling defaults the
# ablation specs pin (bench/ablations/*.yaml `train.config`: the gap braking rule off), i.e. the shipped default
# of 2026-12-18 to 2026-12-20. Training is the CPU profile's; only the checkpoint's sampling defaults differ.
# niva train --profile cpu --config configs/ablation_default.yaml --out checkpoints/niva_cpu_ablation
sample_gap_brake: 0.0
