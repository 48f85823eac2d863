"""NIVA closed-loop sampling (spec section 7): all agents of all rollouts advance one 10 Hz step together.

Per agent and rollout: a style ``b ~ N(0, I)`` and an intention ``z ~ Cat(pi)`` (or the caller's, see
:class:`Controls`), and a standard-normal noise vector ``nu`` drawn ONCE for the whole rollout (the paper's choice,
``noise="fixed"``) or afresh at every step (``noise="fresh"``). At every step the model maps the simulated past of
all agents, the map and that step's traffic-signal states to the closed-loop latent ``N(mu, diag sigma^2)``; the
action is emitted as ``o = A mu + c + R nu`` with ``R R^T = A diag(sigma^2) A^T + eps^2 I`` (the emission's Cholesky
factor) and integrated to world ``x, y, z, heading`` by THE one transform ``niva.model.actions.actions_to_world``.

Where the caller gives a ground-truth pose for an agent and step (:class:`Conditioning`, e.g. the SDC's log), the
latent of that step is replaced by the closed-form posterior ``p(s | o)`` (section 5) and the emitted action is its
mean ``A m + c`` (equal to the observation up to ``eps^2 Sigma_o^-1`` shrinkage, i.e. centimetres at most for the
default ``eps``); ``exact_observations=True`` uses the observed action itself. The next step continues from there.

Speed: the 32 rollouts of a scenario are rows of one batch (``NivaBatch.repeat``), scenarios batch together, the map
and signal encoders run once per scenario (not per rollout) and the temporal attention keeps a key/value cache, so a
step costs one new token per agent (``cached=True``). ``cached=False`` re-encodes the whole simulated past every
step with the teacher-forced ``Niva.predict`` (the benchmark's baseline and the equality test's reference).

Agents that are not simulated (not valid at the current step) never influence simulated ones - they are masked
as keys at every step the closed loop reads - so ``start`` drops them from the network batch (keeping the batch
rectangular with as few of them as it must) and ``step`` returns them at their last pose: on WOMD-like data many
tracks are not valid at the current step, and the network then spends nothing on them.

Randomness: every draw of scenario ``i`` comes from a ``torch.Generator`` seeded with ``seeds[i]`` and is made for
that scenario's own agent count before padding, so a scenario's rollouts never depend on its batch-mates or on
the cached/uncached mode. All tensors here are in the model frame (world minus ``NivaBatch.origin``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from niva.data.features import (
    STOP_STATES,
    NivaBatch,
    centre_line_token_mask,
    nearest_leader,
    stop_line_ahead,
    take_agents,
)
from niva.data.scenario import AgentType
from niva.model.actions import actions_to_world, cap_to_gap, is_kinematic, max_curvature, world_to_actions
from niva.sim.lane_keep import REFRESH_STEPS as LANE_REFRESH_STEPS
from niva.sim.lane_keep import lane_candidates, steer_to_lane, token_lane_segments
from niva.sim.road_guard import EdgeSegments, keep_on_road, road_edge_segments

NoiseMode = Literal["fixed", "fresh"]


@dataclass(frozen=True)
class SamplerOptions:
    """How to sample. ``n_map`` / ``n_agent`` override the trained neighbourhood (the ablation's run-time knob)."""

    num_rollouts: int = 32
    num_steps: int = 80  # T_p at 10 Hz
    noise: NoiseMode = "fixed"  # paper: one nu per agent and rollout; "fresh": a new nu every step
    cached: bool = True  # temporal key/value cache (one token per agent per step) vs re-encoding the past
    n_map: int | None = None
    n_agent: int | None = None
    exact_observations: bool = False  # conditioned steps: emit the observed action instead of the posterior mean
    noise_scale: float = 1.0  # nu is multiplied by this (1 = the model's distribution; 0 = the mean trajectory)
    # fresh noise only: nu is an AR(1) sequence over the steps with this lag-one correlation (still standard normal
    # at every step, so each step keeps the model's distribution); 0 = independent steps, towards 1 = the paper's
    # fixed vector. Why: independent draws of the speed change make a fast-jittering random walk of the speed;
    # correlated ones make slower, wider speed profiles over the 8 s (see `ar1_noise`).
    noise_rho: float = 0.0
    # displacement space: project vehicles' / cyclists' sampled steps onto the kinematic motion constraints (no slip,
    # bounded curvature, no reversing beyond jitter; niva.model.actions.kinematic_action). The kinematic action
    # space always has them.
    constraints: bool = False
    # kinematic action space: a vehicle's / cyclist's step is capped so that its bumper gap to the agent ahead in
    # its corridor (as it stood after the last step, the leader advancing by its own last step) stays at least this
    # many metres; 0 = off (the model alone). A rule on top of the learned model - see README "Levers".
    safety_gap: float = 0.0
    # with the safety gap: cap the speed so that braking at this many m/s^2 still stops at the gap behind a leader
    # braking as hard (``niva.model.actions.cap_to_gap``); 0 = only the last-moment cap.
    gap_brake: float = 0.0
    # with the safety gap: only an agent whose heading is within this many degrees of the follower's is its leader;
    # 180 = any agent in the corridor ahead (the rule as first shipped; the CPU profile has 90 since the lane-keeping
    # rule). Why measured: two oncoming cars that each take the other for their leader stop face to face for good;
    # without the lane-keeping rule they are mostly real conflicts (a car drifted into the oncoming lanes) and leaving
    # them out trades the stops for collisions; with it they are not (README "Levers").
    gap_heading: float = 180.0
    # vehicles' / cyclists' steps never take their box further off the road than it is (niva.sim.road_guard); a
    # rule on top of the learned model like the safety gap, off = the model alone.
    road_guard: bool = False
    # with the road guard: its alternatives may also hold the heading and turn the box about a point this fraction
    # of its length behind the centre (a car's rear axle: 0.3), so a car touching an edge can drive on along it;
    # 0 = the centre only (the rule as first measured). See niva.sim.road_guard.
    road_guard_pivot: float = 0.0
    # vehicles' / cyclists' steps never take their box further across a solid yellow centre line than it is, from
    # the side it is on (niva.sim.road_guard; the map's lines in the policy, else the scene's line tokens). Why: the
    # model's lateral drift on curves crosses into the oncoming lanes, where it meets oncoming cars face to face.
    centre_line_guard: bool = False
    # vehicles more than ``lane_keep_dead_zone`` m off the centre of the lane running their way are steered back
    # towards it, the sampled heading change blended towards a pure-pursuit one with up to this weight per step
    # (niva.sim.lane_keep); 0 = off (the model alone). Why: the model's lateral drift puts cars into the next lane's
    # or the oncoming corridor, where the safety gap stops them and the traffic behind them (README "Levers").
    lane_keep: float = 0.0
    lane_keep_dead_zone: float = 0.15
    # kinematic agents with a red stop line ahead in their lane (``niva.data.features.stop_line_ahead``, the
    # ARROW_STOP / STOP / FLASHING_STOP states) that they can still stop at braking at up to twice this many m/s^2
    # are capped to stop at it, braking at this in time (Gipps' safe speed, as the safety gap); one that cannot is
    # committed and goes on. 0 = off (the model alone). Why: the learned stops at red lights leave about 2 % of the
    # rollouts' agents crossing on red, where the log has none (README "Levers").
    red_light_brake: float = 0.0
    # a pedestrian whose expected step (the model's mean, before noise) is slower than this many m/s stands still
    # instead of taking the noisy sample; 0 = off (the model alone). A rule like the two above: see `_hold_at_rest`.
    rest_speed: float = 0.0
    # Scene-rollout rows per network call (None = all B*R rows at once). On a GPU one call is fastest; on a CPU the
    # map attention of 32 rollouts x N agents x n_map neighbours spills the caches and smaller chunks are faster
    # (see `auto_rows_per_call`). Chunking never changes the result beyond float round-off.
    rows_per_call: int | None = None

    def __post_init__(self) -> None:
        if self.rows_per_call is not None and self.rows_per_call < 1:
            raise ValueError(f"rows_per_call must be >= 1 or None, got {self.rows_per_call}")
        if self.noise not in ("fixed", "fresh"):
            raise ValueError(f"noise must be 'fixed' or 'fresh', got {self.noise!r}")
        if not 0.0 <= self.road_guard_pivot <= 0.5:
            raise ValueError(f"road_guard_pivot must be in [0, 0.5] (of the box length), got {self.road_guard_pivot}")
        if not 0.0 <= self.noise_rho < 1.0:
            raise ValueError(f"noise_rho must be in [0, 1), got {self.noise_rho}")
        if self.red_light_brake < 0:
            raise ValueError(f"red_light_brake must be >= 0 (m/s^2), got {self.red_light_brake}")
        if not 0.0 <= self.lane_keep <= 1.0 or self.lane_keep_dead_zone <= 0:
            raise ValueError(f"lane_keep must be in [0, 1] and lane_keep_dead_zone > 0 (m), got {self.lane_keep}, "
                             f"{self.lane_keep_dead_zone}")
        if not 0.0 <= self.gap_heading <= 180.0:
            raise ValueError(f"gap_heading must be in [0, 180] degrees, got {self.gap_heading}")
        if self.num_rollouts < 1 or self.num_steps < 1:
            raise ValueError(f"num_rollouts and num_steps must be >= 1, got {self.num_rollouts}, {self.num_steps}")


@dataclass
class Controls:
    """Per-agent overrides of the latent factors; shapes [B, N] (same for every rollout) or [B, R, N].

    ``intention``: long, the intention index, -1 = draw from the prior ``pi``. ``style``: float [..., Sb] with
    ``style_mask`` (bool, True = use ``style``; default: everywhere ``style`` is given).
    """

    intention: torch.Tensor | None = None
    style: torch.Tensor | None = None
    style_mask: torch.Tensor | None = None


@dataclass
class Conditioning:
    """Ground-truth poses to condition on: ``pose`` [B, N, T_p, 4] (model frame, future steps 0..T_p-1) and
    ``mask`` [B, N, T_p] (True where observed). The same observation holds in every rollout."""

    pose: torch.Tensor
    mask: torch.Tensor


@dataclass
class SampleResult:
    """``pose`` [B, R, N, T_p, 4] simulated future (model frame); the factors used: ``intention`` [B, R, N] and
    ``style`` [B, R, N, Sb]; ``simulated`` [B, N]: rows that were simulated (valid at the current step)."""

    pose: torch.Tensor
    intention: torch.Tensor
    style: torch.Tensor
    simulated: torch.Tensor

    def world(self, origin: torch.Tensor) -> np.ndarray:
        """``pose`` in the world frame (float64 origin [B, 3] added back) as float32 numpy."""
        out = self.pose.detach().double().cpu().numpy().copy()
        o = origin.detach().double().cpu().numpy()
        out[..., :3] += o[:, None, None, None, :]
        return out.astype(np.float32)


@dataclass
class Draws:
    """Every random number of a sampling run, drawn up front: ``intention`` [B,R,N] long, ``style`` [B,R,N,Sb],
    ``noise`` [B,R,N,O] (fixed) or [B,R,T_p,N,O] (fresh)."""

    intention: torch.Tensor
    style: torch.Tensor
    noise: torch.Tensor

    def rollout(self, r: int) -> "Draws":
        """The draws of rollout ``r`` only (R = 1): running rollouts one at a time reproduces the batched run."""
        return Draws(self.intention[:, r : r + 1], self.style[:, r : r + 1], self.noise[:, r : r + 1])


def ar1_noise(nu: torch.Tensor, rho: float) -> torch.Tensor:
    """Independent standard normals ``nu`` [R, T, ...] turned into an AR(1) sequence along dim 1 with lag-one
    correlation ``rho``: ``x_0 = nu_0``, ``x_t = rho x_(t-1) + sqrt(1 - rho^2) nu_t``, standard normal at every
    step (stationary from the first)."""
    out = torch.empty_like(nu)
    out[:, 0] = nu[:, 0]
    c = math.sqrt(1.0 - rho * rho)
    for t in range(1, nu.shape[1]):
        out[:, t] = rho * out[:, t - 1] + c * nu[:, t]
    return out


def draw_factors(model, agent_counts: list[int], n_pad: int, seeds: list[int] | np.ndarray, options: SamplerOptions,
                 controls: Controls | None = None, device: torch.device | str = "cpu",
                 log_prior: torch.Tensor | None = None) -> Draws:
    """Draw ``z``, ``b`` and ``nu`` per scenario from its own seed (for its own agent count, then padded), and apply
    the caller's :class:`Controls`. ``log_prior`` [B,N,K]: a per-agent intention prior (the conditional prior);
    None draws every agent from the global ``pi``."""
    cfg = model.cfg
    R, T, Da, Sb = options.num_rollouts, options.num_steps, cfg.action_dim, cfg.style_dim
    log_pi = model.intention_prior().detach().float().cpu()
    zs, bs, nus = [], [], []
    for i, (n, seed) in enumerate(zip(agent_counts, seeds)):
        g = torch.Generator().manual_seed(int(seed) & ((1 << 63) - 1))
        if log_prior is None:
            z = torch.multinomial(log_pi.exp(), R * max(n, 1), replacement=True,
                                  generator=g).reshape(R, max(n, 1))[:, :n]
        else:
            probs = log_prior[i, :max(n, 1)].detach().float().cpu().exp()
            z = torch.multinomial(probs, R, replacement=True, generator=g).T[:, :n]
        b = torch.randn(R, n, Sb, generator=g)
        nu = torch.randn(R, n, Da, generator=g) if options.noise == "fixed" else torch.randn(R, T, n, Da, generator=g)
        if options.noise == "fresh" and options.noise_rho > 0:
            nu = ar1_noise(nu, options.noise_rho)
        pad = n_pad - n
        zs.append(torch.nn.functional.pad(z, (0, pad)))
        bs.append(torch.nn.functional.pad(b, (0, 0, 0, pad)))
        nus.append(torch.nn.functional.pad(nu, (0, 0, 0, pad)))
    draws = Draws(torch.stack(zs).to(device), torch.stack(bs).to(device),
                  torch.stack(nus).to(device) * options.noise_scale)
    if controls is not None:
        draws = apply_controls(draws, controls)
    return draws


def _per_rollout(x: torch.Tensor, R: int, lead: int) -> torch.Tensor:
    """[B, N, ...] or [B, R, N, ...] -> [B, R, N, ...] (``lead`` = number of dims of the [B, N] form)."""
    return x[:, None].expand(x.shape[0], R, *x.shape[1:]) if x.dim() == lead else x


def apply_controls(draws: Draws, controls: Controls) -> Draws:
    B, R, N = draws.intention.shape
    z, b = draws.intention, draws.style
    if controls.intention is not None:
        want = _per_rollout(torch.as_tensor(controls.intention, device=z.device).long(), R, 2)
        if want.shape != z.shape:
            raise ValueError(f"Controls.intention: expected [B, N] or [B, R, N] = {tuple(z.shape)}, "
                             f"got {tuple(want.shape)}")
        z = torch.where(want >= 0, want, z)
    if controls.style is not None:
        style = _per_rollout(torch.as_tensor(controls.style, device=b.device, dtype=b.dtype), R, 3)
        if style.shape != b.shape:
            raise ValueError(f"Controls.style: expected [B, N, Sb] or [B, R, N, Sb] = {tuple(b.shape)}, "
                             f"got {tuple(style.shape)}")
        mask = controls.style_mask
        mask = torch.ones(style.shape[:-1], dtype=torch.bool, device=b.device) if mask is None else _per_rollout(
            torch.as_tensor(mask, device=b.device).bool(), R, 2)
        b = torch.where(mask[..., None], style, b)
    return Draws(z, b, draws.noise)


# ================================================================================================ the stepper


@dataclass
class SamplerState:
    """Everything between two steps (rows = scene-major B*R). Treat as opaque outside this module."""

    batch: NivaBatch  # repeated history batch (B*R rows); pose/valid grow in the non-cached mode
    ctx: object  # niva.model.niva.SceneContext (rows B*R), a new one when the harness's signal states change
    sig_state: torch.Tensor  # [B*R, Ts, L] the signal states in use (logged, or held past the data)
    sig_ok: torch.Tensor  # [B*R, L] lanes with a usable stop point (as features.scene_features decides)
    draws: Draws
    pred: object  # niva.model.niva.Prediction of the next step (fields [B*R, N, D])
    caches: list | None  # one RolloutCache per row chunk (cached mode)
    chunks: list  # row slices of the network calls
    last_pose: torch.Tensor  # [B*R, N, 4]
    simulated: torch.Tensor  # [B*R, N] rows the sampler moves
    k: int  # future steps emitted so far
    B: int
    R: int
    conditioning: Conditioning | None
    history_len: int
    last_dx: torch.Tensor | None = None  # [B*R, N] the last longitudinal step (kinematic action space)
    agent_order: torch.Tensor | None = None  # [B*R, N'] the batch's agents in the network rows (None: all N)
    full_pose: torch.Tensor | None = None  # [B*R, N, 4] every agent's pose at the current step (non-simulated stay)
    full_draws: Draws | None = None  # the draws for all N agents (what a SampleResult reports)
    full_simulated: torch.Tensor | None = None  # [B*R, N]
    road_edges: EdgeSegments | None = None  # road-edge segments of the rows (niva.sim.road_guard), on first use
    centre_lines: EdgeSegments | None = None  # solid yellow centre-line segments of the rows, the same
    lane_centres: EdgeSegments | None = None  # vehicle lane-centre segments of the rows (niva.sim.lane_keep)
    lane_candidates: torch.Tensor | None = None  # [B*R, N, k] those nearest each agent, searched every few steps


def _repeat_rows(x: torch.Tensor | None, R: int) -> torch.Tensor | None:
    return None if x is None else x.repeat_interleave(R, dim=0)


def simulated_first(simulated: torch.Tensor) -> torch.Tensor | None:
    """[B, N'] agent indices: each scene's simulated agents (in order), then as many others as keep the batch
    rectangular (N' = the largest simulated count); None when that is every agent (nothing to drop)."""
    n = max(1, int(simulated.sum(1).max()))
    if n >= simulated.shape[1]:
        return None
    return torch.argsort((~simulated).to(torch.int8), dim=1, stable=True)[:, :n]


def _take_draws(draws: Draws, order: torch.Tensor) -> Draws:
    return Draws(take_agents(draws.intention, order, 2), take_agents(draws.style, order, 2),
                 take_agents(draws.noise, order, 2 if draws.noise.dim() == 4 else 3))


def auto_rows_per_call(device: torch.device | str, num_agents: int, n_map: int, d_model: int) -> int | None:
    """A CPU-friendly chunk: about 2^20 floats of map-attention keys (rows x agents x n_map x d_model) per call.
    Measured on this project's 2-core Xeon: the paper model (d 128, n_map 128, 22 agents) ran ~1.5x faster per
    rollout in chunks of 1-2 rollouts than in one call of 32, while the small CPU profile was fastest in one call.
    None (one call) on a GPU."""
    if torch.device(device).type != "cpu":
        return None
    return max(1, (1 << 20) // max(1, num_agents * n_map * d_model))


def _rows(obj, sl: slice):
    """A dataclass of batch-first tensors (NivaBatch, SceneContext) restricted to rows ``sl`` (views)."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = v[sl] if isinstance(v, torch.Tensor) else (v[sl] if isinstance(v, list) else v)
    return dataclasses.replace(obj, **out)


def _held_from(x: torch.Tensor, t: int, value: torch.Tensor) -> torch.Tensor:
    """A copy of ``x`` [BR, T, ...] with every step from ``t`` on set to ``value`` [BR, ...]."""
    out = x.clone()
    out[:, t:] = value[:, None].to(x.dtype)
    return out


def _cat_preds(preds):
    if len(preds) == 1:
        return preds[0]
    return dataclasses.replace(preds[0], **{f.name: torch.cat([getattr(p, f.name) for p in preds], dim=0)
                                            for f in dataclasses.fields(preds[0])})


class ClosedLoopSampler:
    """Spec section 7 as a stepper (the harness's runner owns the loop) and as one call (:meth:`sample`)."""

    def __init__(self, model, options: SamplerOptions = SamplerOptions()):
        self.model = model
        self.options = options

    @torch.no_grad()
    def draw(self, batch: NivaBatch, seeds, controls: Controls | None = None) -> Draws:
        """Every random draw of a run on ``batch`` (:func:`draw_factors`), with the model's intention prior: the
        global ``pi``, or ``p(z | history, map)`` per agent for a conditional-prior model."""
        counts = [int(c) for c in batch.agent_mask.sum(1).tolist()]
        log_prior = None
        if getattr(self.model, "intention_cond", None) is not None:
            log_prior = self.model.intention_log_prior(batch.truncate(self.model.cfg.num_history))
        return draw_factors(self.model, counts, batch.agent_mask.shape[1], list(seeds), self.options, controls,
                            batch.pose.device, log_prior)

    # ------------------------------------------------------------------------------------------ start
    @torch.no_grad()
    def start(self, batch: NivaBatch, seeds, controls: Controls | None = None,
              conditioning: Conditioning | None = None, draws: Draws | None = None) -> SamplerState:
        """Encode the history of ``batch`` (its first ``cfg.num_history`` steps; later steps, if any, are used only
        for their logged signal states) and predict the first future step."""
        model, opt = self.model, self.options
        cfg = model.cfg
        dev = batch.pose.device
        Th = cfg.num_history
        if batch.pose.shape[2] < Th:
            raise ValueError(f"batch has {batch.pose.shape[2]} steps; the sampler needs the {Th} history steps")
        B, N = batch.agent_mask.shape
        R, Tp = opt.num_rollouts, opt.num_steps
        if draws is None:
            draws = self.draw(batch, seeds, controls)
        R = draws.intention.shape[1]
        full_draws, full_sim = draws, batch.agent_mask & batch.valid[:, :, Th - 1]
        full_pose = _repeat_rows(batch.pose[:, :, Th - 1], R)
        order = simulated_first(full_sim)  # drop agents that are never simulated (see the module docstring)
        if order is not None:
            batch, draws = batch.select_agents(order), _take_draws(draws, order)
            if conditioning is not None:
                conditioning = Conditioning(take_agents(conditioning.pose.to(dev), order, 1),
                                            take_agents(conditioning.mask.to(dev), order, 1))
            B, N = batch.agent_mask.shape
        hist = batch.truncate(Th)
        # Signals: the logged state of each step where the batch has it, else the last known one, for all steps
        # 0 .. Th+Tp-1 (the runner may overwrite future rows as the harness hands them over, see `step`).
        Ts_total = Th + Tp
        Ts = batch.sig_state.shape[1]
        idx = torch.arange(Ts_total, device=dev).clamp(max=Ts - 1)
        sig_state = batch.sig_state[:, idx]
        sig_ok = batch.sig_valid.any(1) | (batch.sig_pose.abs().sum(-1) > 0)  # lanes features kept (stop point set)
        full = dataclasses.replace(hist, sig_state=sig_state, sig_valid=(sig_state > 0) & sig_ok[:, None])
        ctx = model.encode_context(full)  # once per scenario, then shared by its R rollouts
        ctx = dataclasses.replace(ctx, **{f.name: _repeat_rows(getattr(ctx, f.name), R)
                                          for f in dataclasses.fields(ctx)})
        rep = hist.repeat(R)
        simulated = _repeat_rows(batch.agent_mask & batch.valid[:, :, Th - 1], R)
        z = draws.intention.reshape(B * R, N)
        b = draws.style.reshape(B * R, N, -1)
        step_rows = opt.rows_per_call or B * R
        chunks = [slice(i, min(i + step_rows, B * R)) for i in range(0, B * R, step_rows)]
        preds, caches = [], [] if opt.cached else None
        for sl in chunks:
            if opt.cached:
                # rows of one scene share their history: its encodings are computed once per scene in the chunk
                p, c = model.init_cache(_rows(ctx, sl), rep.pose[sl], rep.valid[sl], z[sl], b[sl],
                                        n_map=opt.n_map, n_agent=opt.n_agent,
                                        repeats=math.gcd(R, sl.start, sl.stop - sl.start))
                caches.append(c)
            else:
                p = self._reencode(_rows(rep, sl), _rows(ctx, sl), z[sl], b[sl])
            preds.append(p)
        pred = _cat_preds(preds)
        if conditioning is not None:
            conditioning = Conditioning(_repeat_rows(conditioning.pose.to(dev), R),
                                        _repeat_rows(conditioning.mask.to(dev), R))
        last_dx = None
        if model.kinematic_space:
            last_action, _ = world_to_actions(rep.pose[:, :, Th - 2 : Th], rep.valid[:, :, Th - 2 : Th])
            last_dx = last_action[:, :, 1, 0]  # 0 for an agent first seen at "now": it starts from standstill
        return SamplerState(
            batch=rep, ctx=ctx, sig_state=_repeat_rows(sig_state, R), sig_ok=_repeat_rows(sig_ok, R), draws=draws,
            pred=pred, caches=caches, chunks=chunks, last_pose=rep.pose[:, :, Th - 1], simulated=simulated, k=0,
            B=B, R=R, conditioning=conditioning, history_len=Th, last_dx=last_dx,
            agent_order=None if order is None else _repeat_rows(order, R), full_pose=full_pose, full_draws=full_draws,
            full_simulated=_repeat_rows(full_sim, R),
        )

    def _reencode(self, rep: NivaBatch, ctx, z, b):
        """Non-cached prediction of the next step: the whole past through the teacher-forced full pass."""
        pred = self.model.predict(rep, z, b, n_map=self.options.n_map, n_agent=self.options.n_agent, ctx=ctx)
        return dataclasses.replace(pred, **{f.name: getattr(pred, f.name)[:, :, -1] for f in dataclasses.fields(pred)})

    # ------------------------------------------------------------------------------------------ one step
    @torch.no_grad()
    def step(self, state: SamplerState, signal_state: torch.Tensor | None = None,
             predict_next: bool = True) -> tuple[torch.Tensor, SamplerState]:
        """Emit future step ``state.k`` for every agent of every rollout -> pose [B, R, N, 4] (model frame).

        ``signal_state`` [B, L] (optional): the harness's signal states of this step, used from here on (held for
        later steps until the next one arrives). ``predict_next=False`` skips the network for the last step.
        """
        model, opt = self.model, self.options
        B, R, k = state.B, state.R, state.k
        if k >= opt.num_steps:
            raise RuntimeError(f"all {opt.num_steps} steps are already simulated")
        pred = state.pred
        BR, N, _ = state.last_pose.shape
        nu = state.draws.noise[:, :, k] if opt.noise == "fresh" else state.draws.noise
        nu = nu.reshape(BR, N, -1)
        o = model.emission.sample(pred.mu, pred.var, nu)  # normalised observation [BR, N, O]
        types = state.batch.agent_type
        # the kinematic space always has the motion constraints; the paper's displacements only on request
        action = model.decode_action(o, types, state.last_dx, constrain=model.kinematic_space or opt.constraints)
        if opt.rest_speed > 0:
            action = self._hold_at_rest(pred, types, action)
        if model.kinematic_space and opt.lane_keep > 0:
            if state.lane_centres is None:
                scenes = _rows(state.batch, slice(None, None, R))
                state = dataclasses.replace(state, lane_centres=token_lane_segments(scenes).repeat_rows(R))
            if state.lane_candidates is None or k % LANE_REFRESH_STEPS == 0:
                ahead = state.last_dx.clamp(min=0.0) * (LANE_REFRESH_STEPS / 2)  # half-way to the next search
                state = dataclasses.replace(state, lane_candidates=lane_candidates(state.last_pose, state.lane_centres,
                                                                                   ahead))
            action = steer_to_lane(state.last_pose, action, (types == AgentType.VEHICLE) & state.simulated,
                                   state.lane_centres, max_curvature(types), opt.lane_keep, opt.lane_keep_dead_zone,
                                   dt=model.cfg.dt, candidates=state.lane_candidates)
        if model.kinematic_space and opt.safety_gap > 0:
            action = self._keep_gap(state, action)
        if model.kinematic_space and opt.red_light_brake > 0:
            action = self._stop_at_red(state, action)
        if opt.road_guard or opt.centre_line_guard:
            if opt.road_guard and state.road_edges is None:
                scenes = _rows(state.batch, slice(None, None, R))  # rows are scene-major: one per scene
                state = dataclasses.replace(state, road_edges=road_edge_segments(scenes).repeat_rows(R))
            if opt.centre_line_guard and state.centre_lines is None:
                scenes = _rows(state.batch, slice(None, None, R))
                lines = road_edge_segments(scenes, centre_line_token_mask).repeat_rows(R)
                state = dataclasses.replace(state, centre_lines=lines)
            apply = is_kinematic(types) & state.simulated
            action = keep_on_road(state.last_pose, action, state.batch.size, apply,
                                  state.road_edges if opt.road_guard else None, pivot=opt.road_guard_pivot,
                                  lines=state.centre_lines if opt.centre_line_guard else None)
        if state.conditioning is not None and bool(state.conditioning.mask[:, :, k].any()):
            obs_pose = state.conditioning.pose[:, :, k]
            obs_action, _ = world_to_actions(torch.stack([state.last_pose, obs_pose], dim=2))
            obs_action = obs_action[:, :, 1]
            if opt.exact_observations:
                action_obs = obs_action
            else:
                o_obs = model.encode_action(obs_action, types, state.last_dx)
                m, _ = model.emission.posterior(pred.mu, pred.var, o_obs)  # p(s | o), closed form (Cholesky)
                # the posterior mean as it is (no motion constraint on an observed step)
                action_obs = model.decode_action(model.emission.mean(m).float(), types, state.last_dx, constrain=False)
            action = torch.where(state.conditioning.mask[:, :, k, None], action_obs, action)
        pose = actions_to_world(state.last_pose, action)
        pose = torch.where(state.simulated[..., None], pose, state.last_pose)
        t = state.history_len + k  # absolute step just emitted
        if signal_state is not None:
            state = self._set_signals(state, t, torch.as_tensor(signal_state, device=pose.device))
        next_pred, caches, batch = state.pred, state.caches, state.batch
        if predict_next and k + 1 < opt.num_steps:
            valid = state.simulated
            preds = []
            if opt.cached:
                caches = []
                for sl, cache in zip(state.chunks, state.caches):
                    p, c = model.step(cache, pose[sl], valid[sl])
                    preds.append(p)
                    caches.append(c)
            else:
                batch = dataclasses.replace(
                    state.batch, pose=torch.cat([state.batch.pose, pose[:, :, None]], dim=2),
                    valid=torch.cat([state.batch.valid, valid[:, :, None]], dim=2),
                    sig_state=state.sig_state[:, : t + 1], sig_valid=state.ctx.sig_valid[:, : t + 1],
                )
                z = state.draws.intention.reshape(BR, N)
                b = state.draws.style.reshape(BR, N, -1)
                for sl in state.chunks:
                    preds.append(self._reencode(_rows(batch, sl), _rows(state.ctx, sl), z[sl], b[sl]))
            next_pred = _cat_preds(preds)
        full_pose = pose if state.agent_order is None else state.full_pose.scatter(
            1, state.agent_order[..., None].expand(-1, -1, 4), pose)
        last_dx = None if state.last_dx is None else torch.where(state.simulated, action[..., 0], state.last_dx)
        state = dataclasses.replace(state, pred=next_pred, caches=caches, batch=batch, last_pose=pose, k=k + 1,
                                    full_pose=full_pose, last_dx=last_dx)
        return full_pose.reshape(B, R, -1, 4), state

    def _hold_at_rest(self, pred, types: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Pedestrians whose expected step is slower than ``rest_speed`` stand still (heading kept).

        Why: one unimodal Gaussian step averages "wait" and "walk", so a waiting pedestrian's sampled step has
        walking-scale noise; fed back as its own history, that noise reads as walking and compounds (measured: 84 %
        of the rollouts of pedestrians that stand still in the history and the log end more than 1 m away). The
        model's mean alone never starts them either, so with this rule a standing pedestrian stays standing until
        the model expects it to walk. Pedestrians only: the kinematic space's gradual starts from standstill (speed
        grows by about 0.02 m per step) would be held for ever."""
        model = self.model
        mean = model.emission.mean(pred.mu).float() * model.observation_scale(types)  # a pedestrian's step as it is
        slow = mean[..., :2].norm(dim=-1) < self.options.rest_speed * model.cfg.dt
        at_rest = (types == AgentType.PEDESTRIAN) & slow
        return torch.where(at_rest[..., None], torch.zeros_like(action), action)

    def _keep_gap(self, state: SamplerState, action: torch.Tensor) -> torch.Tensor:
        """Cap kinematic agents' longitudinal steps so the bumper gap to their leader stays >= ``safety_gap`` (and,
        with ``gap_brake``, so that they can still stop there braking that hard). Leaders: within ``gap_heading``."""
        opt = self.options
        has, gap, j = self._leaders(state)
        apply = has & self.model.kinematic_mask(state.batch.agent_type) & state.simulated
        return cap_to_gap(action, gap, state.last_dx.gather(1, j), apply, opt.safety_gap,
                          brake=opt.gap_brake, dt=self.model.cfg.dt)

    def _leaders(self, state: SamplerState) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(has, bumper gap, index)`` [BR, N] of each agent's leader for the safety gap: the nearest simulated
        agent ahead in its corridor (``nearest_leader``) whose heading is within ``gap_heading``."""
        deg = self.options.gap_heading
        has, gap, j = nearest_leader(state.last_pose[:, :, None], state.simulated[:, :, None], state.batch.size,
                                     max_heading=None if deg >= 180.0 else math.radians(deg))
        return has[:, 0], gap[:, 0], j[:, 0]

    def _stop_at_red(self, state: SamplerState, action: torch.Tensor) -> torch.Tensor:
        """Cap kinematic agents' longitudinal steps so they stop before a red stop line ahead in their lane (the
        signal state of the step being emitted), braking at ``red_light_brake`` in time; an agent that would need
        more than twice that to stop (already at the line, too fast) is committed and keeps its step."""
        opt, batch = self.options, state.batch
        if batch.sig_pose.shape[1] == 0:
            return action
        row = min(state.history_len + state.k, state.sig_state.shape[1] - 1)
        has, dist = stop_line_ahead(state.last_pose[:, :, None], batch.sig_pose, state.sig_state[:, row:row + 1],
                                    STOP_STATES)
        gap = dist[:, 0] - 0.5 * batch.size[..., 0]  # front bumper to the line [BR, N]
        speed = state.last_dx.clamp(min=0.0) / self.model.cfg.dt
        can_stop = speed**2 <= 2.0 * (2.0 * opt.red_light_brake) * gap.clamp(min=1e-3)
        apply = has[:, 0] & can_stop & (gap > 0) & self.model.kinematic_mask(batch.agent_type) & state.simulated
        gap = torch.where(apply, gap, torch.zeros_like(gap))
        return cap_to_gap(action, gap, torch.zeros_like(gap), apply, 0.0, brake=opt.red_light_brake,
                          dt=self.model.cfg.dt)

    def _set_signals(self, state: SamplerState, t: int, signal_state: torch.Tensor) -> SamplerState:
        """``state`` with signal rows t.. (held until the next update) set to the harness's states [B, L] of step t:
        new signal tensors, a new context and caches on it (nothing of ``state`` is written)."""
        s = _repeat_rows(signal_state.long(), state.R)
        L = state.sig_state.shape[2]
        if s.shape != (state.sig_state.shape[0], L):
            raise ValueError(f"signal_state: expected [B, L={L}], got {tuple(signal_state.shape)}")
        if torch.equal(state.sig_state[:, t], s):
            return state
        sig_state = _held_from(state.sig_state, t, s)
        ctx = dataclasses.replace(state.ctx, sig_state=sig_state,
                                  sig_emb=_held_from(state.ctx.sig_emb, t, self.model.signal_encoder(s)),
                                  sig_valid=_held_from(state.ctx.sig_valid, t, (s > 0) & state.sig_ok))
        caches = None if state.caches is None else [
            self.model.with_context(cache, _rows(ctx, sl)) for sl, cache in zip(state.chunks, state.caches)]
        return dataclasses.replace(state, sig_state=sig_state, ctx=ctx, caches=caches)

    # ------------------------------------------------------------------------------------------ whole run
    @torch.no_grad()
    def sample(self, batch: NivaBatch, seeds, controls: Controls | None = None,
               conditioning: Conditioning | None = None, draws: Draws | None = None) -> SampleResult:
        """All ``num_steps`` steps of ``num_rollouts`` rollouts for every scene of ``batch`` (signal states: the
        batch's logged ones where it has them, then held)."""
        state = self.start(batch, seeds, controls, conditioning, draws)
        poses = []
        for k in range(self.options.num_steps):
            pose, state = self.step(state, predict_next=k + 1 < self.options.num_steps)
            poses.append(pose)
        B, N = batch.agent_mask.shape
        return SampleResult(
            pose=torch.stack(poses, dim=3), intention=state.full_draws.intention, style=state.full_draws.style,
            simulated=state.full_simulated.reshape(B, state.R, N)[:, 0],
        )

    @torch.no_grad()
    def sample_sequential(self, batch: NivaBatch, seeds, controls: Controls | None = None) -> SampleResult:
        """The rollouts one at a time (R = 1 per run) with the batched run's draws: the benchmark's third mode."""
        draws = self.draw(batch, seeds, controls)
        one = ClosedLoopSampler(self.model, dataclasses.replace(self.options, num_rollouts=1))
        runs = [one.sample(batch, seeds, draws=draws.rollout(r)) for r in range(self.options.num_rollouts)]
        return SampleResult(
            pose=torch.cat([r.pose for r in runs], dim=1), intention=draws.intention, style=draws.style,
            simulated=runs[0].simulated,
        )
