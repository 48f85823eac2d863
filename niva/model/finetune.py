"""Closed-loop fine-tuning against covariate shift [choice beyond the paper; ``NivaConfig.finetune_steps``].

Teacher forcing trains NIVA only on logged states; in closed loop it meets its own slightly-off states, errors
compound (the heading drift that bends straight roads into arcs). The fix of the 2024 leaderboard's leader (CAT-K
rollout fine-tuning, Zhang et al. 2024), in NIVA's continuous action space:

1. *Guided rollout* (no gradient): from the logged history, the model runs closed loop with the E-step's
   intention (the lane-graph label's code where ``intention_labels`` gives one) and the mean style of the log
   (``finetune_style`` "prior": a style drawn from N(0, I)); at every step it draws ``K`` candidate actions from
   its own predictive distribution and executes the one whose pose is closest to the logged pose of that step.
   The rollout stays near the log but visits the states the model itself produces.
2. *Targets* (``finetune_target``): "best" (default) - the executed closest-of-K action itself, so the model
   raises the likelihood of its own best-tracking step from the states it visits (a plausible step, on its own
   support; a winner-takes-all form of CAT-K's "closest token" target); or "recovery" - the action from each
   rolled-out state straight to the logged next pose (``niva.model.actions.recovery_actions``,
   ``Niva.loss(target_pose=...)``), which after a drift of decimetres asks for a physically implausible jump.
   Either way the usual variational-EM loss runs on the rolled-out batch (with the plain style KL where
   ``style_free_bits_in_finetune`` is off).

``finetune_loss(model, batch, K, generator)`` is one fine-tuning step's objective; ``niva.model.train`` runs it
for ``finetune_steps`` steps after the teacher-forced schedule.
"""

from __future__ import annotations

import dataclasses

import torch

from niva.data.features import NivaBatch
from niva.model.actions import actions_to_world, world_to_actions, wrap_angle

HEADING_WEIGHT = 2.0  # m per rad: how a candidate's heading error counts against its position error


@torch.no_grad()
def guided_rollout(model, batch: NivaBatch, candidates: int, generator: torch.Generator | None = None,
                   constraints: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """``(pose [B,N,T,4], valid [B,N,T])``: the logged history, then the closest-of-``candidates`` closed-loop
    rollout for every agent valid at the current step (others keep their log). Dropout off."""
    cfg = model.cfg
    Th, T = cfg.num_history, batch.pose.shape[2]
    was = model.training
    model.train(False)
    try:
        z = model.infer_intention(batch).argmax(-1)  # the label's code where the batch has one
        b, _ = model.infer_style(batch)
        if cfg.finetune_style == "prior":  # drive with a style drawn as sampling draws it
            b = torch.randn(b.shape, generator=generator, device=b.device, dtype=b.dtype)
        ctx = model.encode_context(batch)
        pred, cache = model.init_cache(ctx, batch.pose[:, :, :Th], batch.valid[:, :, :Th], z, b)
        sim = batch.agent_mask & batch.valid[:, :, Th - 1]
        last = batch.pose[:, :, Th - 1]
        hist_actions, _ = world_to_actions(batch.pose[:, :, Th - 2 : Th], batch.valid[:, :, Th - 2 : Th])
        last_dx = hist_actions[:, :, 1, 0]
        constrain = constraints or model.kinematic_space  # as the sampler decodes its steps
        out = [batch.pose[:, :, :Th]]
        for t in range(Th, T):
            mean, L = model.emission.marginal(pred.mu, pred.var)  # [B,N,4], [B,N,4,4]
            nu = torch.randn((candidates, *mean.shape), generator=generator, device=mean.device)
            nu[0] = 0.0  # the mean is always a candidate
            o = mean[None] + (L[None] @ nu[..., None])[..., 0]  # [K,B,N,4] normalised observations
            action = model.decode_action(o, batch.agent_type, last_dx, constrain=constrain)
            cand = actions_to_world(last[None].expand_as(action), action)  # [K,B,N,4]
            logged, ok = batch.pose[:, :, t], batch.valid[:, :, t]
            dh = wrap_angle(cand[..., 3] - logged[None, ..., 3])
            err = (cand[..., :2] - logged[None, ..., :2]).norm(dim=-1) + HEADING_WEIGHT * dh.abs()
            pick = torch.where(ok, err.argmin(0), torch.zeros_like(ok, dtype=torch.long))  # [B,N]
            idx = pick[None, ..., None].expand(1, *pick.shape, 4)
            pose = cand.gather(0, idx)[0]
            chosen = action.gather(0, idx)[0]
            pose = torch.where(sim[..., None], pose, last)
            last_dx = torch.where(sim, chosen[..., 0], last_dx)
            last = pose
            out.append(pose[:, :, None])
            if t + 1 < T:
                pred, cache = model.step(cache, pose, sim)
    finally:
        model.train(was)
    pose = torch.cat(out, dim=2)
    future = torch.zeros_like(batch.valid)
    future[:, :, Th:] = sim[..., None]
    valid = torch.where(future, True, batch.valid) & batch.agent_mask[..., None]
    keep_log = ~sim[..., None] | (torch.arange(T, device=pose.device) < Th)
    pose = torch.where(keep_log[..., None], batch.pose, pose)
    return pose, valid


def finetune_loss(model, batch: NivaBatch, candidates: int, generator: torch.Generator | None = None,
                  train_model=None, constraints: bool = True, target: str = "best"):
    """One closed-loop fine-tuning objective: ``(loss, logs)`` on a guided rollout of ``batch``. ``target``:
    "best" trains on the rollout's own executed (closest-of-K) actions, "recovery" on the steps from each rolled
    state straight back to the logged next pose. ``train_model``: the module to call (a DDP wrapper)."""
    pose, valid = guided_rollout(model, batch, candidates, generator, constraints)
    rolled = dataclasses.replace(batch, pose=pose, valid=valid)
    kl = {} if model.cfg.style_free_bits_in_finetune else {"style_free_bits": 0.0}  # plain KL in this stage
    if target == "best":
        return (train_model or model)(rolled, **kl)
    return (train_model or model)(rolled, target_pose=batch.pose, target_valid=batch.valid, **kl)
