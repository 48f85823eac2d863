# Lever study: short_ours (1,200 teacher-forced steps at batch 4) + 300 closed-loop fine-tuning steps.
action_space: kinematic
intention_prior: conditional
batch_size: 4
max_steps: 1200
warmup_steps: 60
eval_every: 300
checkpoint_every: 300
# + closed-loop fine-tuning (resumed from runs/short_ours at step 1,200 with finetune_steps changed)
finetune_steps: 300
leader_features: false
lane_features: false
