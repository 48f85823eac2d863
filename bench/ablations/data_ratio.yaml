# Data-ratio ablation (NIVA-SPEC section 8): train on 1 %, 10 %, 20 %, 100 % of the training scenarios (a fixed
# subset per seed, chosen by the trainer's --data-ratio), evaluate each model: realism, minADE and the buckets.
# train.ratio_budget says what a smaller ratio keeps equal (niva.jobs.ablation_budget): `epochs` (the default, the
# paper's setup: the paper profile's 20 epochs, the standard profile's schedule scaled by the ratio, so smaller
# subsets see fewer steps) or `steps` (every ratio the full model's optimiser budget; the quick profile's 150).
# Run: make ablation-data-ratio [PROFILE=quick|standard|paper]
name: data_ratio
title: "Training-data ratio"
grid:
  train.data_ratio: [0.01, 0.1, 0.2, 1.0]
seeds: [0]
data:
  source: synth
  synth_dir: data/synth
  synth_profile: default
eval:
  rollouts: 32
  metric_config: "2024"
report:
  metrics: [realism_meta_metric, min_ade, kinematic_metrics, interactive_metrics, map_based_metrics]
  reference: {train.data_ratio: 1.0}  # the full training set
  published: data_ratio
  plot_x: train.data_ratio
  plot_metrics: [realism_meta_metric, min_ade]
  caption: "One model per training-data ratio (a fixed subset of the training scenarios per seed)."
profiles:
  quick:
    data: {max_val_scenarios: 4}
    train: {profile: cpu, config: {sample_gap_brake: 0.0, sample_lane_keep: 0.0, sample_gap_heading: 180.0,
                                   sample_red_light_brake: 0.0, intention_labels: none,
                                   estep_likelihood_weight: 1.0, estep_use_prior: false,
                                   estep_goal_weight: 0.0, finetune_steps: 300},
            max_steps: 150, device: cpu, torch_threads: 1, tensorboard: false, ratio_budget: steps}
    eval: {engine: auto, device: cpu, torch_threads: 1, warmup_scenarios: 0}  # no ms/scenario in this table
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
    # ratio_budget: epochs (the default, the paper's setup): a 10 % model gets 10 % of the schedule's steps.
    # `ratio_budget: steps` gives every ratio the full 1,600 + 300 steps: up to about 1.5 h more with two slots
    # (less where the plateau rule stops a small, overfitting subset early).
  paper:
    data: {source: womd, womd_dir: "${WOMD}"}
    train: {profile: paper, device: cuda, launcher: "torchrun --standalone --nproc_per_node=${NPROC:-4}"}
    eval: {engine: official, device: cuda, workers: 16}
