# Adaptive-norm block ablation (NIVA-SPEC section 8): 1, 2, 3 closed-loop blocks. Besides realism and minADE the
# job records the parameter count and the peak training memory of one batch, so the paper's "3 blocks ran out of
# GPU memory" becomes a measured memory curve (GPU: torch.cuda.max_memory_allocated; CPU: peak-RSS delta of a
# training step - provenance.json and the table say which). A cell that runs out of memory is recorded as such.
# Run: make ablation-blocks [PROFILE=quick|standard|paper]
name: blocks
title: "Number of adaptive-norm blocks"
grid:
  train.n_blocks: [1, 2, 3]
seeds: [0]
data:
  source: synth
  synth_dir: data/synth
  synth_profile: default
eval:
  rollouts: 32
  metric_config: "2024"
report:
  metrics: [realism_meta_metric, min_ade, num_parameters, peak_train_memory_mb]
  reference: {train.n_blocks: 1}  # the default model
  published: blocks
  plot_x: train.n_blocks
  plot_metrics: [realism_meta_metric, min_ade, num_parameters, peak_train_memory_mb]
  caption: "One model per number of adaptive-norm blocks; peak memory is that of one training batch."
profiles:
  quick:
    data: {max_val_scenarios: 4}
    train: {profile: cpu, config: {sample_gap_brake: 0.0, sample_lane_keep: 0.0, sample_gap_heading: 180.0,
                                   sample_red_light_brake: 0.0, intention_labels: none,
                                   estep_likelihood_weight: 1.0, estep_use_prior: false,
                                   estep_goal_weight: 0.0, finetune_steps: 300},
            max_steps: 150, device: cpu, torch_threads: 1, tensorboard: false}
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
    # memory_probe_steps: the memory curve, each model's training memory on the same batches (4 teacher-forced
    # + 4 fine-tuning steps, fresh processes): CPU peak-RSS rise, and GPU memory where a GPU is present. It is
    # not part of a model's fingerprint, so the models stay shared with the other two jobs.
    train: {profile: cpu, config: {sample_gap_brake: 0.0, sample_lane_keep: 0.0, sample_gap_heading: 180.0,
                                   sample_red_light_brake: 0.0, intention_labels: none,
                                   estep_likelihood_weight: 1.0, estep_use_prior: false,
                                   estep_goal_weight: 0.0, finetune_steps: 300},
            device: cpu, torch_threads: 1, tensorboard: false, validate: true,
            plateau_min_delta: 0.2, plateau_evals: 3, reuse_checkpoint: models/niva_cpu_ablation.pt,
            memory_probe_steps: 4}
    eval: {engine: fast, device: cpu, torch_threads: 1, warmup_scenarios: 1}
    schedule: {slots: 2}
    report:
      metrics: [realism_meta_metric, min_ade, num_parameters, probe_peak_rss_mb, probe_peak_gpu_mb]
      plot_metrics: [realism_meta_metric, min_ade, num_parameters, probe_peak_rss_mb, probe_peak_gpu_mb]
  paper:
    data: {source: womd, womd_dir: "${WOMD}"}
    train: {profile: paper, device: cuda, launcher: "torchrun --standalone --nproc_per_node=${NPROC:-4}"}
    eval: {engine: official, device: cuda, workers: 16}
