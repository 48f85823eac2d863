"""THE one action <-> world transform of NIVA (used by features, training and the sampler alike).

An *action* (the emission's observation ``o``) is the step from pose ``t-1`` to pose ``t`` expressed in the agent's
own frame at ``t-1`` [choice, spec section 5]::

    o_t = (dx, dy, dz, dheading):  [dx, dy] = Rot(-heading_{t-1}) (p_t - p_{t-1}),  dz = z_t - z_{t-1},
                                   dheading = wrap(heading_t - heading_{t-1})

so it is invariant to a global rotation + translation of the scene, and integrating it back is exact.
Poses are ``[..., 4] = (x, y, z, heading)`` world frame. All functions are pure torch and differentiable.
"""

from __future__ import annotations

import math

import torch

POSE_DIM = 4
ACTION_DIM = 4


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angle wrapped to [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def actions_to_world(prev_pose: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """One integration step: pose ``t`` from pose ``t-1`` [..., 4] and action ``o_t`` [..., 4] (unnormalised)."""
    x, y, z, h = prev_pose.unbind(-1)
    dx, dy, dz, dh = action.unbind(-1)
    c, s = torch.cos(h), torch.sin(h)
    return torch.stack([x + c * dx - s * dy, y + s * dx + c * dy, z + dz, wrap_angle(h + dh)], dim=-1)


def integrate_actions(start_pose: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Poses [..., S, 4] after each of ``S`` actions [..., S, 4], starting from ``start_pose`` [..., 4]."""
    poses = []
    pose = start_pose
    for k in range(actions.shape[-2]):
        pose = actions_to_world(pose, actions[..., k, :])
        poses.append(pose)
    return torch.stack(poses, dim=-2)


def recovery_actions(poses: torch.Tensor, valid: torch.Tensor, target: torch.Tensor, target_valid: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Actions [..., T, 4] from each pose ``poses[t-1]`` to the TARGET pose ``target[t]`` (``world_to_actions``
    between two sequences; ``action[..., 0, :]`` is zero), valid where both are: what takes a simulated state back
    onto the log (closed-loop fine-tuning's targets)."""
    prev, cur = poses[..., :-1, :], target[..., 1:, :]
    h = prev[..., 3]
    c, s = torch.cos(h), torch.sin(h)
    ddx = cur[..., 0] - prev[..., 0]
    ddy = cur[..., 1] - prev[..., 1]
    step = torch.stack(
        [c * ddx + s * ddy, -s * ddx + c * ddy, cur[..., 2] - prev[..., 2], wrap_angle(cur[..., 3] - h)], dim=-1
    )
    actions = torch.cat([torch.zeros_like(poses[..., :1, :]), step], dim=-2)
    ok = torch.cat([torch.zeros_like(valid[..., :1]), valid[..., :-1] & target_valid[..., 1:]], dim=-1)
    return torch.where(ok[..., None], actions, torch.zeros_like(actions)), ok


def world_to_actions(poses: torch.Tensor, valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Actions [..., T, 4] of a pose sequence [..., T, 4]; ``action[..., 0, :]`` is zero (no previous pose).

    Returns ``(actions, action_valid)``: an action is valid where both its poses are (``valid`` [..., T] bool,
    default all valid); invalid actions are zero. (The steps of a sequence to itself: ``recovery_actions``.)
    """
    if valid is None:
        valid = torch.ones(poses.shape[:-1], dtype=torch.bool, device=poses.device)
    return recovery_actions(poses, valid, poses, valid)


# ------------------------------------------------------------------------------------------ kinematic action space
# [choice beyond the paper, ``NivaConfig.action_space = "kinematic"``] For vehicles and cyclists the emitted
# observation's first component is the CHANGE of the longitudinal step, ``dv_t = dx_t - dx_{t-1}`` (an acceleration
# times dt^2), instead of the step ``dx_t`` itself; the lateral step ``dy`` is not free but the no-slip chord of the
# arc the heading change describes (``dy = dx tan(dh / 2)``), the step is never backwards beyond tracker jitter
# (``MAX_REVERSE_STEP``), and ``|dh|`` is bounded by
# a curvature limit times the distance travelled. So sampling noise integrates into a smooth speed profile (a
# random walk of the speed, as a throttle does) instead of i.i.d. speed jitter, a standing car cannot turn on the
# spot or slide sideways, and every rollout is physically drivable. Logged trajectories are inverted exactly into
# this space by ``kinematic_observation`` (the dx of a logged step is what it is; only its *encoding* changes), as
# Waymax's ``InvertibleBicycleModel`` inverts logs into its controls. Pedestrians (and other types) keep the paper's
# displacements.

KINEMATIC_TYPES = (1, 3)  # AgentType: vehicle, cyclist
# Curvature bound (1/m) of a kinematic step and a small allowance (rad) for heading jitter of a standing agent.
MAX_CURVATURE = {1: 0.25, 3: 0.5}
STANDSTILL_DH = 0.004
# How far (m) one step may go backwards: the size of a standing agent's tracker jitter (logged positions jitter by
# ~1 cm a step). Why not 0: a standing car's logged steps are zero-mean jitter, and a step clamped at 0 turns that
# jitter into a rectified random walk of the speed - the car creeps forwards metres over 8 s.
MAX_REVERSE_STEP = 0.03


def is_kinematic(agent_type: torch.Tensor) -> torch.Tensor:
    """bool [...]: agents whose actions use the kinematic space (vehicles, cyclists)."""
    out = torch.zeros(agent_type.shape, dtype=torch.bool, device=agent_type.device)
    for t in KINEMATIC_TYPES:
        out |= agent_type == t
    return out


def max_curvature(agent_type: torch.Tensor) -> torch.Tensor:
    """float [...]: the curvature bound per agent (vehicles 0.25 / m, a 4 m turning radius; cyclists 0.5 / m)."""
    out = torch.full(agent_type.shape, MAX_CURVATURE[1], dtype=torch.float32, device=agent_type.device)
    return torch.where(agent_type == 3, torch.full_like(out, MAX_CURVATURE[3]), out)


def cap_to_gap(action: torch.Tensor, gap: torch.Tensor, lead_dx: torch.Tensor, apply: torch.Tensor,
               min_gap: float, brake: float = 0.0, dt: float = 0.1) -> torch.Tensor:
    """Cap the longitudinal step of ``action`` [..., 4] where ``apply`` so that the bumper ``gap`` to the leader,
    which advances by ``lead_dx`` (its last step), stays at least ``min_gap``: ``dx <= max(gap + lead_dx - min_gap,
    0)``, the no-slip ``dy`` recomputed. The sampler's optional safety rule (``SamplerOptions.safety_gap``).

    ``brake`` > 0 (m/s^2) also caps the speed ``v = dx / dt`` at Gipps' safe speed: the largest ``v`` from which,
    after this step, braking at ``brake`` stops within ``gap - min_gap`` plus the stopping distance of a leader at
    ``v_l = lead_dx / dt`` braking as hard, ``v dt + v^2 / 2b <= gap - min_gap + v_l^2 / 2b``. Why: the plain cap
    lets a vehicle keep its speed until the gap and then stop in one step (an impossible deceleration, and a
    follower that stands where the log's, braking early, still rolls)."""
    lead = lead_dx.clamp(min=0.0)
    cap = (gap + lead - min_gap).clamp(min=0.0)
    if brake > 0:
        v_lead = lead / dt
        room = (gap - min_gap).clamp(min=0.0)
        v_safe = -brake * dt + torch.sqrt((brake * dt) ** 2 + 2.0 * brake * room + v_lead**2)
        cap = torch.minimum(cap, v_safe * dt)
    limit = apply & (action[..., 0] > cap)
    dx = torch.where(limit, cap, action[..., 0])
    dy = torch.where(limit, dx * torch.tan(0.5 * action[..., 3]), action[..., 1])
    return torch.stack([dx, dy, action[..., 2], action[..., 3]], dim=-1)


def kinematic_observation(actions: torch.Tensor, action_valid: torch.Tensor, kinematic: torch.Tensor,
                          prev_actions: torch.Tensor | None = None, prev_valid: torch.Tensor | None = None,
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """Observation-space actions [B,N,T,4] (unnormalised) and validity: for ``kinematic`` agents [B,N] the first
    component becomes ``dx_t - dx_{t-1}`` (valid where both steps are); others unchanged. ``prev_actions`` /
    ``prev_valid`` [B,N,T,4] / [B,N,T]: the action the agent took into step ``t-1``'s pose when it is not
    ``actions[t-1]`` (recovery targets of closed-loop fine-tuning); default, the previous action itself."""
    if prev_actions is None:
        prev_actions, prev_valid = actions, action_valid
    prev_dx = torch.cat([torch.zeros_like(prev_actions[..., :1, 0]), prev_actions[..., :-1, 0]], dim=-1)
    prev_valid = torch.cat([torch.zeros_like(prev_valid[..., :1]), prev_valid[..., :-1]], dim=-1)
    kin = kinematic[..., None]
    obs = actions.clone()
    obs[..., 0] = torch.where(kin, actions[..., 0] - prev_dx, actions[..., 0])
    valid = torch.where(kin, action_valid & prev_valid, action_valid)
    return obs * valid[..., None], valid


def kinematic_action(obs: torch.Tensor, prev_dx: torch.Tensor, kinematic: torch.Tensor,
                     curvature: torch.Tensor) -> torch.Tensor:
    """The physical action [..., 4] of an observation-space action ``obs`` [..., 4]: kinematic agents advance
    ``dx = max(prev_dx + dv, -MAX_REVERSE_STEP)`` with ``|dh| <= curvature * |dx| + STANDSTILL_DH`` and the no-slip
    ``dy``; others take ``obs`` as it is."""
    dx = (prev_dx + obs[..., 0]).clamp(min=-MAX_REVERSE_STEP)
    bound = curvature * dx.abs() + STANDSTILL_DH
    dh = torch.maximum(torch.minimum(obs[..., 3], bound), -bound)
    dy = dx * torch.tan(0.5 * dh)
    kin = torch.stack([dx, dy, obs[..., 2], dh], dim=-1)
    return torch.where(kinematic[..., None], kin, obs)
