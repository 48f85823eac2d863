# Neighbourhood ablation (NIVA-SPEC section 8, first ablation table): ONE trained model, evaluated with the
# N_map nearest map elements x N_agent nearest agents as run-time arguments of the NIVA policy. ms/scenario is the
# wall time of the 32 closed-loop rollouts of a scenario, measured in this job on this machine (after a warm-up);
# cpu_ms_per_scenario is the process CPU time of the same rollouts (steadier than wall time on a shared machine).
# Run: make ablation-neighbors [PROFILE=quick|standard|paper]  ==  niva ablation bench/ablations/neighbors.yaml --profile P
name: neighbors
title: "Neighbourhood size N_map x N_agent (one trained model)"
grid:
  eval.n_map: [64, 128, 256]
  eval.n_agent: [2, 5]
seeds: [0]
data:
  source: synth
  synth_dir: data/synth
  synth_profile: default
eval:
  rollouts: 32
  metric_config: "2024"
report:
  metrics: [realism_meta_metric, min_ade, ms_per_scenario, cpu_ms_per_scenario]
  reference: {eval.n_map: 128, eval.n_agent: 5}  # the paper model's own neighbourhood
  published: neighbors
  plot_x: eval.n_map
  plot_series: eval.n_agent
  caption: "One model trained once, evaluated at each neighbourhood setting."
profiles:
  # quick: this 2-core CPU box; the three jobs together in under 30 minutes. Small CPU model and budget,
  # synthetic data, a few validation scenarios, the fast metric engine.
  quick:
    data: {max_val_scenarios: 4}
    train: {profile: cpu, config: {sample_gap_brake: 0.0, sample_lane_keep: 0.0, sample_gap_heading: 180.0,
                                   sample_red_light_brake: 0.0, intention_labels: none,
                                   estep_likelihood_weight: 1.0, estep_use_prior: false,
                                   estep_goal_weight: 0.0, finetune_steps: 300},
            max_steps: 150, device: cpu, torch_threads: 1, tensorboard: false}
    eval: {engine: auto, device: cpu, torch_threads: 1}
  # standard: converged CPU models on this 2-core box, all three jobs in about 2.5 h (README "Ablations").
  # NivaConfig.profile("cpu") - the shipped default's config and schedule (1,600 teacher-forced steps + 300
  # fine-tuning steps, the max-steps cap), with the sampling defaults of issue 17 (`train.config` pins the gap
  # braking rule off, as it was until 2026-12-20, so the tables stay those of the runs that made them) - with the
  # plateau rule: the teacher-forced stage ends early once the best validation NLL improved by less than 0.2 nats
  # over the last 3 evaluations (600 steps). That model, committed as models/niva_cpu_ablation.pt (the shipped
  # file of 2026-12-18, byte for byte), is reused for every cell equal to it (seed 0 of the default: it meets the
  # rule at its cap).
  # All 64 validation scenarios x 32 rollouts, seeds 0 and 1, two cells side by side (one core each).
  # Keep train/eval/data identical in the three specs: the jobs then share the seed-1 default model and the
  # evaluation of the default cell.
  standard:
    seeds: [0, 1]
    data: {max_val_scenarios: null}
    train: {profile: cpu, config: {sample_gap_brake: 0.0, sample_lane_keep: 0.0, sample_gap_heading: 180.0,
                                   sample_red_light_brake: 0.0, intention_labels: none,
                                   estep_likelihood_weight: 1.0, estep_use_prior: false,
                                   estep_goal_weight: 0.0, finetune_steps: 300},
            device: cpu, torch_threads: 1, tensorboard: false, validate: true,
            plateau_min_delta: 0.2, plateau_evals: 3, reuse_checkpoint: models/niva_cpu_ablation.pt}
    eval: {engine: fast, device: cpu, torch_threads: 1, warmup_scenarios: 1}
    schedule: {slots: 2}
    # The grid around the CPU model's own N_map 16 x N_agent 4 (0.5x, 1x, 2x as the paper's 64/128/256 around its
    # 128; the paper's figures are for its grid, so no published columns here).
    grid: {eval.n_map: [8, 16, 32], eval.n_agent: [2, 4]}
    report: {reference: {eval.n_map: 16, eval.n_agent: 4}, published: null}
  # paper: the paper's model and training settings (NivaConfig defaults: D=128, 1 block, 20 epochs, batch 12,
  # AdamW 2e-4 warm-up/cosine) on a real WOMD download: make ablation-neighbors PROFILE=paper WOMD=/data/womd
  # Training goes through the launcher (4 GPUs, torchrun); scoring with the official engine, as published.
  paper:
    data: {source: womd, womd_dir: "${WOMD}"}
    train: {profile: paper, device: cuda, launcher: "torchrun --standalone --nproc_per_node=${NPROC:-4}"}
    eval: {engine: official, device: cuda, workers: 16}
