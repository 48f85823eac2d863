# Controllability lever (issue 13): configs/levers/ctrl_goal.yaml with anchored goal means (niva.model.goals,
# goal_means: anchored): each intention's goal is a learned anchor plus one context offset shared by all
# intentions (m_k = a_k + f(h)), so a code is the same displacement from the context's prediction in every scene,
# where the free form (m_k = f_k(h)) reached NMI 0.128 with four codes meaning "straight".
# niva train --profile cpu --config configs/levers/ctrl_goal_anchored.yaml --out runs/ctrl_goal_anchored
intention_reset_every: 100
style_free_bits: 2.0
estep_goal_weight: 20.0
goal_means: anchored
# trained with the CPU profile of the time: 300 closed-loop fine-tuning steps (the profile has 900 since 2026-12-20)
finetune_steps: 300
