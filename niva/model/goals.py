"""The end-point goal the intention E-step can score [choice beyond the paper; ``NivaConfig.estep_goal_weight``].

Why: the paper's E-step scores each intention by the teacher-forced likelihood of the logged future. There the
history already predicts every next step, so the intention barely changes the likelihood and the assignment
follows small differences, not manoeuvres (the controllability study: 92 % of the agents in one code, NMI 0.075
against the true intention). Where an agent *ends up* does depend on the manoeuvre, so the goal lever adds, per
intention ``k``, the log-density of the agent's logged end pose under a Gaussian ``N(m_k, diag v_k)`` that a head
predicts from the agent's history and map (``Niva.goal_head``): a mixture-density "where does it go" model whose
components are the intentions. The E-step then sorts agents by destination, and the decoder, conditioned on that
``z``, learns to drive to it.

- :func:`goal_target`: the goal of every agent: its pose at the window's last step in the frame of its pose at
  the summary step, scaled by :data:`GOAL_SCALE` (along, across, heading change), with ``end_speed``
  (``NivaConfig.goal_end_speed``) also its speed over the last step (/ :data:`END_SPEED_SCALE`), with its
  validity. Why the speed: "stop" is defined by how an agent ends, not where; without it the tight "stop"
  component also takes slow straight drivers that end near where a stopped agent would.
- :func:`goal_components`: the head's output as per-intention means and log-variances, in one of two forms
  (``NivaConfig.goal_means``): ``free``, every intention's mean its own output of the head (``m_k = f_k(h)``), or
  ``anchored``, a learned anchor per intention plus one context offset shared by all (``m_k = a_k + f(h)``). Why the
  second: with free means a code's destination may differ from context to context (a code can stand for "left" in
  one scene and "straight" in another); with anchors every code is one fixed displacement from where the context
  says the agent is heading, the same everywhere, which is what a reader of the codes needs.
- :func:`goal_log_likelihood`: ``log N(goal; m_k, diag v_k)`` [B,N,K].
- :func:`kmeans_anchors`: K distinct starting means from one batch of goals (farthest-point seeding + a few Lloyd
  steps), so the K components start apart instead of tied (a tie gives every agent to one code).
"""

from __future__ import annotations

import math

import torch

from niva.model.actions import wrap_angle
from niva.model.config import GOAL_MEANS

GOAL_DIM = 3  # (along, across, heading change); + 1 with the end speed (goal_dim)
GOAL_SCALE = (20.0, 5.0, 0.5)  # m, m, rad: what one unit of the goal space is
END_SPEED_SCALE = 10.0  # m/s: one unit of the end-speed dimension
GOAL_LOG_VAR = (-8.0, 4.0)  # clamp of the goal components' log-variances (scaled units)


def goal_dim(end_speed: bool = False) -> int:
    """How many numbers one goal has: :data:`GOAL_DIM`, plus one for the end speed."""
    return GOAL_DIM + int(end_speed)


def goal_target(pose: torch.Tensor, valid: torch.Tensor, index: torch.Tensor,
                current_index: torch.Tensor, end_speed: bool = False,
                dt: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    """``(goal [B,N,D], ok [B,N])``: each agent's pose at the last step ``T - 1`` relative to its pose at ``index``
    [B,N] (rotated into that heading), divided by :data:`GOAL_SCALE`; with ``end_speed`` (D = 4) also the speed of
    its last step (``T - 2`` -> ``T - 1`` over ``dt`` s) / :data:`END_SPEED_SCALE`. ``ok``: valid at both steps
    (and at ``T - 2`` with ``end_speed``), with the last step after the scene's ``current_index`` [B] (a goal is a
    future: a scene without one has none)."""
    B, N, T, _ = pose.shape
    start = pose.gather(2, index[..., None, None].expand(B, N, 1, pose.shape[-1]))[:, :, 0]
    end = pose[:, :, -1]
    dx, dy = end[..., 0] - start[..., 0], end[..., 1] - start[..., 1]
    c, s = torch.cos(start[..., 3]), torch.sin(start[..., 3])
    goal = torch.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(end[..., 3] - start[..., 3])], dim=-1)
    goal = goal / goal.new_tensor(GOAL_SCALE)
    ok = valid[:, :, -1] & valid.gather(2, index[..., None])[..., 0] & (current_index < T - 1)[:, None]
    if end_speed:
        step = (pose[:, :, -1, :2] - pose[:, :, -2, :2]).norm(dim=-1)
        goal = torch.cat([goal, (step / (dt * END_SPEED_SCALE))[..., None]], dim=-1)
        ok = ok & valid[:, :, -2]
    return torch.where(ok[..., None], goal, torch.zeros_like(goal)), ok


def goal_head_outputs(num_intentions: int, means: str, dim: int = GOAL_DIM) -> int:
    """How many numbers the goal head emits per agent for goals of ``dim`` numbers: ``free``, K means and K
    log-variances; ``anchored``, one shared offset and K log-variances (the K anchors are parameters)."""
    if means not in GOAL_MEANS:
        raise ValueError(f"goal_means must be one of {GOAL_MEANS}, got {means!r}")
    return num_intentions * 2 * dim if means == "free" else (1 + num_intentions) * dim


def goal_components(head_out: torch.Tensor, anchors: torch.Tensor | None = None, dim: int = GOAL_DIM
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mean, log_var)`` [B,N,K,dim] of the head's output [B,N,n] (:func:`goal_head_outputs`). Without
    ``anchors``, the free form: per intention the mean then the log-variance. With ``anchors`` [K,dim], the
    anchored form: the first dim numbers are the offset every intention shares (``m_k = a_k + offset``), the
    rest the K log-variances. Log-variances are clamped to :data:`GOAL_LOG_VAR`."""
    out = head_out.float()
    B, N = out.shape[:2]
    if anchors is None:
        mean, log_var = out.reshape(B, N, -1, 2, dim).unbind(dim=3)
    else:
        dim = anchors.shape[-1]
        offset, rest = out[..., :dim], out[..., dim:]
        mean = offset[:, :, None] + anchors.float()
        log_var = rest.reshape(B, N, -1, dim)
    return mean, log_var.clamp(*GOAL_LOG_VAR)


def goal_log_likelihood(goal: torch.Tensor, mean: torch.Tensor, log_var: torch.Tensor) -> torch.Tensor:
    """``log N(goal; m_k, diag exp(lv_k))`` [B,N,K] of ``goal`` [B,N,D] under the components [B,N,K,D] of
    :func:`goal_components`."""
    err = goal.float()[:, :, None] - mean
    return -0.5 * ((err * err) * (-log_var).exp() + log_var + math.log(2 * math.pi)).sum(-1)


def kmeans_anchors(goals: torch.Tensor, k: int, iters: int = 10) -> torch.Tensor:
    """``[k, D]`` means of ``goals`` [n, D] (n >= 1): farthest-point seeding from the point nearest
    the overall mean, then ``iters`` Lloyd steps (an empty cluster keeps its seed). Deterministic. Fewer distinct
    goals than ``k`` repeat the last seed."""
    goals = goals.float()
    first = (goals - goals.mean(0)).norm(dim=1).argmin()
    seeds = [goals[first]]
    dist = (goals - seeds[0]).norm(dim=1)
    for _ in range(1, k):
        nxt = int(dist.argmax())
        seeds.append(goals[nxt])
        dist = torch.minimum(dist, (goals - goals[nxt]).norm(dim=1))
    centres = torch.stack(seeds)
    for _ in range(iters):
        label = torch.cdist(goals, centres).argmin(dim=1)
        for j in range(k):
            members = goals[label == j]
            if len(members):
                centres[j] = members.mean(0)
    return centres
