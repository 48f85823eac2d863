"""NIVA: the whole model in one file (spec sections 2-6), nanoGPT-style, with DiT-style adaLN-Zero blocks.

Note for the sampler (issue 6) - the public API, shapes with B scenes (or scene x rollout), N agents, T steps,
D = ``cfg.d_model`` (also the latent width S), O = 4 (action dim), K intentions, Sb = ``cfg.style_dim``::

    model = Niva(cfg)                                   # or niva.model.checkpoint.load_checkpoint(path)
    batch = collate([scene_features(arr, cfg)]).repeat(32)      # niva.data.features; B*R rows, scene-major
    ctx   = model.encode_context(batch)                 # map + signal tokens, once per batch (SceneContext)
    # styles / intentions: b [B,N,Sb] (e.g. torch.randn), z [B,N] long (e.g. model.sample_intention(...))
    pred, cache = model.init_cache(ctx, batch.pose[:, :, :11], batch.valid[:, :, :11], z, b,
                                   n_map=None, n_agent=None)  # history -> prediction of step 11
    # pred.mu, pred.var: [B,N,D] closed-loop latent N(mu, diag var) of the NEXT step; pred.mu_hat/var_hat: open loop
    o = model.emission.sample(pred.mu, pred.var, nu)    # [B,N,4] normalised action; nu ~ N(0, I) [B,N,4]
    action = model.decode_action(o, batch.agent_type, prev_dx)   # m / rad in the agent frame (kinematic: + last dx)
    pose = actions_to_world(prev_pose, action)          # niva.model.actions: THE action<->world transform
    pred, cache = model.step(cache, pose, valid)        # one new token per agent, KV cache; -> next prediction
    cache = model.with_context(cache, new_ctx)          # new signal states from some step on (a new SceneContext:
                                                        # contexts and caches are never written in place)
    # posterior update when an observation is given: model.emission.posterior(pred.mu, pred.var, o) -> (m, P)
    # emission.marginal(mu, var) -> (mean [..,4], chol [..,4,4]); emission.log_prob(o, mu, var)

    model.predict(batch, z, b, n_map=, n_agent=)        # the same predictions for EVERY step, re-encoding the
                                                        # whole past (teacher forced); pred.mu[:, :, t] predicts t+1
    model.infer_style(batch) -> (mean [B,N,Sb], log_var [B,N,Sb])   # q(b) from the whole trajectory at t = T_h
    model.infer_intention(batch) -> probs [B,N,K]                    # q(z) as the loss forms it (estep_intention,
                                                                     # + a labelled batch's labels)
    model.intention_prior() -> log pi [K];  model.loss(batch) -> (loss, logs)   # training objective (section 6)
    model.intention_log_likelihood(batch) -> (ll [B,N,K], seen [B,N])  # the E-step's scores before prior / goal
    model.goal_log_likelihood(batch) -> (ll [B,N,K], has_goal [B,N])  # the goal lever (estep_goal_weight > 0)
    model.map_query(batch) -> MapQuery      # what the conditional prior and the goal head read (one search)

``step`` takes the *world* pose (x, y, z, heading, translated by ``batch.origin``) of every agent at the new step
and derives the action and the agent-token features itself (``niva.data.features.agent_token_features``), so
logged and simulated steps are featurised identically. Signal states at a step past the batch's last signal step
reuse the last one [choice]. ``init_cache`` + ``step`` equal ``predict`` to float tolerance (tested).

Architecture (every [choice] is a ``NivaConfig`` field; see README "NIVA model and training"):
encoders (agent / map / signal: embedding of the discrete feature ++ continuous features -> MLP -> D) ->
causal temporal blocks (intention embedding added to the tokens; keys/values = token + R_tj over a window) ->
heads mu_hat, log var_hat (open-loop prior) -> adaptive-norm blocks (map+signal cross-attention over the
``n_map`` nearest elements, agent-to-agent over the ``n_agent`` nearest agents at the same step, adaLN-Zero
modulation from style + intention) -> mu, log var = log var_hat + zero-initialised correction -> emission.
All attention is over *gathered* neighbours [P, k, D]: memory is linear in agents x steps x k.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from niva.data.features import (
    AGENT_FEATURE_DIM,
    CONTEXT_FEATURE_DIM,
    LANE_FEATURE_DIM,
    NUM_MAP_TOKEN_TYPES,
    NivaBatch,
    agent_token_features,
    context_features,
    lane_features,
    lane_mask,
)
from niva.model.actions import (
    is_kinematic,
    kinematic_action,
    kinematic_observation,
    max_curvature,
    recovery_actions,
    world_to_actions,
    wrap_angle,
)
from niva.model.config import NivaConfig
from niva.model.emission import LinearGaussianEmission, kl_categorical, kl_diag_gaussian_std_normal
from niva.model.goals import (
    goal_components,
    goal_dim,
    goal_head_outputs,
    goal_log_likelihood,
    goal_target,
    kmeans_anchors,
)
from niva.model.neighbours import (
    MapCandidates,
    build_candidates,
    nearest_agents,
    nearest_map_tokens,
    nearest_with_candidates,
    padding_distance,
)

# ================================================================================================ building blocks


class MLP(nn.Module):
    def __init__(self, d_in: int, d_hidden: int, d_out: int, dropout: float = 0.0):
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden)
        self.fc2 = nn.Linear(d_hidden, d_out)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(F.gelu(self.fc1(x))))


def relative_geometry(q_pose: torch.Tensor, q_time: torch.Tensor, k_pose: torch.Tensor,
                      k_time: torch.Tensor | None) -> torch.Tensor:
    """``[|d_ij|, angle(v_i, d_ij), dtheta_ij, dt_ij]`` [..., k, 4] for queries [..., 3] (x, y, heading) at
    ``q_time`` [...] and keys [..., k, 3] at ``k_time`` [..., k]. The angle is measured in the query's frame, so all
    four are invariant to a global rotation + translation. ``k_time`` None: the keys are at the query's time
    (map and agent-to-agent keys), dt_ij = 0 is left out and the result is [..., k, 3] (``RelativeEncoding``
    knows dt = 0 then)."""
    d = k_pose[..., :2] - q_pose[..., None, :2]
    c, s = torch.cos(q_pose[..., 2]), torch.sin(q_pose[..., 2])
    lx = c[..., None] * d[..., 0] + s[..., None] * d[..., 1]
    ly = -s[..., None] * d[..., 0] + c[..., None] * d[..., 1]
    dist = torch.sqrt(lx * lx + ly * ly + 1e-12)
    angle = torch.atan2(ly, lx)
    dtheta = wrap_angle(k_pose[..., 2] - q_pose[..., None, 2])
    if k_time is None:
        return torch.stack([dist, angle, dtheta], dim=-1)
    dt = k_time - q_time[..., None]
    return torch.stack([dist, angle, dtheta, dt], dim=-1)


class RelativeEncoding(nn.Module):
    """``R_ij = MLP(gamma(x_ij))``, ``gamma(x) = [cos 2 pi F x, sin 2 pi F x]`` with FIXED ``F ~ N(0, sigma^2)``
    (one row of ``n`` frequencies per input scalar [choice]; a buffer, never trained)."""

    def __init__(self, cfg: NivaConfig):
        super().__init__()
        g = torch.Generator().manual_seed(1234)
        self.register_buffer("freqs", torch.randn(4, cfg.fourier_features, generator=g) * cfg.fourier_sigma)
        self.register_buffer(
            "scale",
            torch.tensor([1.0 / cfg.rel_distance_scale, 1.0 / math.pi, 1.0 / math.pi, 1.0 / cfg.rel_time_scale])
        )
        self.mlp = MLP(8 * cfg.fourier_features, cfg.d_model, cfg.d_model)

    def forward(self, geometry: torch.Tensor) -> torch.Tensor:
        """``geometry`` [..., 4] from ``relative_geometry``, or [..., 3] when dt = 0 (keys at the query's time)."""
        n_in = geometry.shape[-1]
        # gamma as ONE cos of an affine map: phases (2 pi scale_i g_i) F_if for every input i and frequency f, once as
        # they are and once shifted by -pi/2 (cos(x - pi/2) = sin x), from the block-diagonal [n_in, 2 n_in n]
        # frequency matrix (the other terms are exact zeros). No broadcast product, no separate sin, no cat: each
        # was a measurable share of a sampler step on a CPU. Never under autocast: bf16 phases of tens of radians
        # would be garbage.
        freq_block = torch.block_diag(*self.freqs[:n_in, None, :].unbind(0)) * (2 * math.pi * self.scale[:n_in, None])
        m = freq_block.shape[1]
        shift = torch.cat([freq_block.new_zeros(m), freq_block.new_full((m,), -0.5 * math.pi)])
        with torch.autocast(geometry.device.type, enabled=False):
            g = geometry.reshape(-1, n_in)
            phases = torch.addmm(shift.to(g.dtype), g, torch.cat([freq_block, freq_block], dim=1).to(g.dtype))
            feats = torch.cos(phases).reshape(*geometry.shape[:-1], 2 * m)  # [cos(x), sin(x)]
        if n_in == 4:
            return self.mlp(feats)
        # dt = 0: its Fourier features are cos = 1 and sin = 0, so fc1 sees them as a constant - fold it into the
        # bias and skip a quarter of the features (the same function; saves that share of fc1 and the cos/sin)
        n = self.freqs.shape[1]
        w = self.mlp.fc1.weight
        bias = self.mlp.fc1.bias + w[:, 3 * n : 4 * n].sum(1)
        w_kept = torch.cat([w[:, : 3 * n], w[:, 4 * n : 7 * n]], dim=1)
        return self.mlp.drop(self.mlp.fc2(F.gelu(F.linear(feats, w_kept, bias))))


class RelativeAttention(nn.Module):
    """Multi-head attention of one query per row over ``k`` gathered keys with a relative encoding added to keys
    and values: ``softmax(q (W_k (x_j + R_ij))^T) W_v (x_j + R_ij)``. Rows with no valid key output 0.

    No key is ever projected: with ``u_ij = x_j + R_ij`` and per head h, ``q_h . W_k,h u_ij = (W_k,h^T q_h) . u_ij``
    and ``sum_j a_hj W_v,h u_ij = W_v,h (sum_j a_hj u_ij)``. So the query is mapped into key space once, the keys'
    weighted sums are mapped out once, and a pair costs ~2hD multiply-adds instead of the 2D^2 of projecting
    ``x_j + R_ij`` - the same values up to float round-off; measured on this project's CPU 1.9x faster at the CPU
    profile's shapes (D 32, k 16) and 7x at the paper's map attention (D 128, k 128). Callers pass the (normalised)
    key tokens as they are; ``kv`` holds ``[W_k; W_v]`` (a bias-free Linear, so checkpoints keep their layout)."""

    def __init__(self, d: int, n_heads: int, dropout: float):
        super().__init__()
        self.h = n_heads
        self.q = nn.Linear(d, d, bias=False)
        self.kv = nn.Linear(d, 2 * d, bias=False)
        self.out = nn.Linear(d, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, query: torch.Tensor, keys: torch.Tensor, rel: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``query`` [..., D], ``keys`` [..., k, D] (key tokens), ``rel`` [..., k, D], ``mask`` [..., k]."""
        *lead, k, d = keys.shape
        h = self.h
        c = d // h
        q = self.q(query).reshape(-1, h, c)  # [P, h, c]
        P = q.shape[0]
        w_k, w_v = self.kv.weight.view(2, h, c, d).unbind(0)  # [h, c, D] each
        # q_h -> W_k,h^T q_h / sqrt(c): one [h, P, c] @ [h, c, D] matmul
        q_key = torch.bmm(q.transpose(0, 1), w_k.to(q.dtype)).transpose(0, 1) * (1.0 / math.sqrt(c))  # [P, h, D]
        u = (keys + rel).reshape(P, k, d)
        # bmm over rows of (k x D) @ (D x h): measured faster than broadcast products here for k >= 8
        scores = torch.bmm(u, q_key.to(u.dtype).transpose(1, 2)).float()  # [P, k, h]
        m = mask.reshape(P, k, 1)
        scores = scores.masked_fill(~m, torch.finfo(scores.dtype).min)
        attn = torch.softmax(scores, dim=1) * m
        attn = self.drop(attn).to(u.dtype)
        mixed = torch.bmm(attn.transpose(1, 2), u)  # [P, h, D]: sum_j a_hj u_ij
        out = torch.bmm(mixed.transpose(0, 1), w_v.to(mixed.dtype).transpose(1, 2))  # [h, P, c]: W_v,h (...)
        return self.out(out.transpose(0, 1).reshape(*lead, d))


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


def gather_rows(table: torch.Tensor, index: torch.Tensor, table_row: torch.Tensor | None = None) -> torch.Tensor:
    """``table`` [B, R, C], ``index`` [B, ...] long -> [B, ..., C]. Row copies with ``index_select`` on the flattened
    table: the same values as ``table.gather(1, index.expand(.., C))``, ~7x faster on a CPU (whole rows, no
    per-element index). ``table_row`` [B'] (optional): index row i reads table row ``table_row[i]`` (a table shared
    by several index rows, e.g. the rollouts of one scene; ``index`` is then [B', ...])."""
    _, R, C = table.shape
    B = index.shape[0]
    rows = torch.arange(B, device=index.device) if table_row is None else table_row
    flat = index.reshape(B, -1) + rows[:, None] * R
    out = table.reshape(-1, C).index_select(0, flat.reshape(-1))
    return out.reshape(*index.shape, C)


# ================================================================================================ encoders


class AgentEncoder(nn.Module):
    """Agent-step token: type embedding ++ local-frame motion features -> MLP -> D."""

    def __init__(self, cfg: NivaConfig):
        super().__init__()
        self.type_emb = nn.Embedding(cfg.num_agent_types, 16)
        lane_dim = LANE_FEATURE_DIM + int(cfg.speed_limit_features) if cfg.lane_features else 0
        extra = (CONTEXT_FEATURE_DIM if cfg.leader_features else 0) + lane_dim
        self.mlp = MLP(16 + AGENT_FEATURE_DIM + extra, cfg.d_model, cfg.d_model)

    def forward(self, feats: torch.Tensor, agent_type: torch.Tensor) -> torch.Tensor:
        t = self.type_emb(agent_type.clamp(0, self.type_emb.num_embeddings - 1))
        t = t.reshape(*t.shape[:2], *([1] * (feats.dim() - 3)), t.shape[-1]).expand(*feats.shape[:-1], -1)
        return self.mlp(torch.cat([t, feats], dim=-1))


class MapEncoder(nn.Module):
    """Map token (polyline segment): type embedding ++ points in the token's own frame -> MLP -> D."""

    def __init__(self, cfg: NivaConfig):
        super().__init__()
        self.type_emb = nn.Embedding(max(cfg.num_map_types, NUM_MAP_TOKEN_TYPES), 16)
        self.mlp = MLP(16 + 2 * cfg.map_points_per_token + 1 + int(cfg.speed_limit_features), cfg.d_model, cfg.d_model)

    def forward(self, feat: torch.Tensor, map_type: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([self.type_emb(map_type), feat], dim=-1))


class SignalEncoder(nn.Module):
    """Traffic-signal token (one controlled lane's stop point at one step): state embedding -> MLP -> D."""

    def __init__(self, cfg: NivaConfig):
        super().__init__()
        self.state_emb = nn.Embedding(cfg.num_signal_states, 16)
        self.mlp = MLP(16, cfg.d_model, cfg.d_model)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.state_emb(state.clamp(0, self.state_emb.num_embeddings - 1)))


# ================================================================================================ blocks


class TemporalBlock(nn.Module):
    """Causal temporal self-attention (pre-LN): query ``LN(x_t)``, keys/values ``LN(x_j) + R_tj``, j in the window
    ending at t; then a feed-forward. The open-loop prior's layers. The intention embedding is added to the agent's
    tokens before the first block (so it is in the current token the query is built from, spec section 4)."""

    def __init__(self, cfg: NivaConfig):
        super().__init__()
        d = cfg.d_model
        self.ln1 = nn.LayerNorm(d)
        self.attn = RelativeAttention(d, cfg.n_heads, cfg.dropout)
        self.ln2 = nn.LayerNorm(d)
        self.mlp = MLP(d, int(cfg.mlp_ratio * d), d, cfg.dropout)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x, keys_fn):
        """``x`` [..., D] queries; ``keys_fn(xn) -> (keys [..., W, D], rel, mask)`` gathers the key tokens
        ``xn = LN(x)`` (full path: from all steps; cached path: the cache plus this step)."""
        xn = self.ln1(x)
        keys, rel, mask = keys_fn(xn)
        x = x + self.drop(self.attn(xn, keys, rel, mask))
        return x + self.mlp(self.ln2(x))


class MapQuery(NamedTuple):
    """A ``MapQueryHead``'s inputs (``Niva.map_query``): each agent's token [B,N,D] and its nearest map/signal
    tokens: key table [B,R,D], indices [B,N,1,k], relative geometry [B,N,1,k,D], mask [B,N,1,k]."""

    token: torch.Tensor
    table: torch.Tensor
    idx: torch.Tensor
    rel: torch.Tensor
    mask: torch.Tensor


class MapQueryHead(nn.Module):
    """A per-agent head on what the agent has seen by "now": its token at its last observed step attends to its
    ``n_map`` nearest map/signal tokens, then an MLP gives ``n_out`` numbers. Two uses [choices beyond the paper]:

    - the conditional intention prior ``p(z | O_<=Th, M)`` (``intention_prior="conditional"``, K logits). Why:
      with the paper's global ``pi`` an agent on a straight road draws "turn left" as often as one at a junction,
      and the sampled intention then steers it off the road. Its output layer starts at zero (a uniform prior;
      ``Niva.initialize_weights``);
    - the goal head (``estep_goal_weight > 0``, ``niva.model.goals``): per intention the mean and log-variance
      of where the agent ends up, which the E-step scores."""

    def __init__(self, cfg: NivaConfig, n_out: int):
        super().__init__()
        d = cfg.d_model
        self.query = nn.Parameter(torch.zeros(d))
        self.ln = nn.LayerNorm(d)
        self.kv = nn.LayerNorm(d)
        self.attn = RelativeAttention(d, cfg.n_heads, cfg.dropout)
        self.ln_out = nn.LayerNorm(d)
        self.mlp = MLP(d, int(cfg.mlp_ratio * d), n_out)

    def forward(self, token, table, idx, rel, mask):
        """``token`` [B,N,D]; map key table [B,R,D] with indices [B,N,1,k], rel [B,N,1,k,D], mask -> [B,N,n_out]."""
        keys = gather_rows(self.kv(table), idx)[:, :, 0]
        x = token + self.attn(self.ln(token) + self.query, keys, rel[:, :, 0], mask[:, :, 0])
        return self.mlp(self.ln_out(x))


class AdaptiveNormBlock(nn.Module):
    """Closed-loop block (spec section 4), DiT adaLN-Zero: scale/shift/gate from style (+ intention), zero-initialised
    (``Niva.initialize_weights``) so the block starts as the identity. Map+signal cross-attention, agent-to-agent
    attention, feed-forward. DiT's ``scale, shift, gate`` are the spec's ``alpha, beta, delta``; ``q1``, ``q4`` are
    the spec's modulated queries."""

    def __init__(self, cfg: NivaConfig):
        super().__init__()
        d = cfg.d_model
        self.ln_map = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.ln_agent = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.ln_mlp = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.kv_map = nn.LayerNorm(d)
        self.kv_agent = nn.LayerNorm(d)
        self.map_attn = RelativeAttention(d, cfg.n_heads, cfg.dropout)
        self.agent_attn = RelativeAttention(d, cfg.n_heads, cfg.dropout)
        self.mlp = MLP(d, int(cfg.mlp_ratio * d), d, cfg.dropout)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(d, 9 * d))

    def project_map(self, map_table: torch.Tensor) -> torch.Tensor:
        """Map/signal key table [B,R,D] -> its normalised key tokens [B,R,D] (constant over a rollout: the cached
        sampler computes it once, ``Niva.init_cache``)."""
        return self.kv_map(map_table)

    def forward(self, mu, cond, map_table, map_idx, map_rel, map_mask, agent_table, agent_idx, agent_rel, agent_mask,
                map_proj=None, map_row=None):
        """``mu`` [B,N,S,D] (starts at mu_hat), ``cond`` [B,N,1,D]; key tables [B,R,D] with neighbour indices
        [B,N,S,k] into them (keys are normalised per table row, then gathered), rel [B,N,S,k,D].
        ``map_proj``: ``project_map(map_table)`` when already computed (then ``map_table`` is not read), with
        ``map_row`` [B] its row for each query row (None: the same row)."""
        (scale_map, shift_map, gate_map, scale_agent, shift_agent, gate_agent,
         scale_mlp, shift_mlp, gate_mlp) = self.modulation(cond).chunk(9, dim=-1)
        q1 = modulate(self.ln_map(mu), shift_map, scale_map)
        map_keys = gather_rows(self.project_map(map_table) if map_proj is None else map_proj, map_idx, map_row)
        mu = mu + gate_map * self.map_attn(q1, map_keys, map_rel, map_mask)
        q4 = modulate(self.ln_agent(mu), shift_agent, scale_agent)
        agent_keys = gather_rows(self.kv_agent(agent_table), agent_idx)
        mu = mu + gate_agent * self.agent_attn(q4, agent_keys, agent_rel, agent_mask)
        return mu + gate_mlp * self.mlp(modulate(self.ln_mlp(mu), shift_mlp, scale_mlp))


# ================================================================================================ outputs / state


@dataclass
class Prediction:
    """Latent predictions of the NEXT step: closed loop ``N(mu, diag var)`` and open-loop prior ``N(mu_hat, ...)``.
    Shapes [B, N, T, D] from ``predict`` and [B, N, D] from ``init_cache`` / ``step``."""

    mu: torch.Tensor
    var: torch.Tensor
    mu_hat: torch.Tensor
    var_hat: torch.Tensor


@dataclass(frozen=True)
class SceneContext:
    """Static per-batch inputs, encoded once and shared by all steps (and rollouts when the batch is repeated).
    Never written in place: new signal states make a new context (``dataclasses.replace``, ``Niva.with_context``)."""

    map_emb: torch.Tensor  # [B, M, D]
    map_pose: torch.Tensor  # [B, M, 3]
    map_mask: torch.Tensor  # [B, M]
    sig_emb: torch.Tensor  # [B, Ts, L, D]
    sig_pose: torch.Tensor  # [B, L, 3]
    sig_valid: torch.Tensor  # [B, Ts, L]
    size: torch.Tensor  # [B, N, 3]
    agent_type: torch.Tensor  # [B, N]
    agent_mask: torch.Tensor  # [B, N]
    sig_state: torch.Tensor | None = None  # [B, Ts, L] the states themselves (the leader features read them)
    lanes: torch.Tensor | None = None  # [B, M] bool: lane-centre tokens (the lane features read them)
    lane_speed: torch.Tensor | None = None  # [B, M] the tokens' speed-limit column (cfg.speed_limit_features)


@dataclass(frozen=True)
class MapKeyTables:
    """A ``SceneContext``'s map+signal key table in the form the adaptive-norm blocks read it: the poses [B,R,3] and,
    per block, the normalised key tokens [B,R,D]. Constant over a rollout, so ``init_cache`` computes it once
    instead of every ``step`` (and ``with_context`` again for a new context). With ``repeats`` > 1 (consecutive
    groups of that many identical context rows: the rollouts of a scene) the tables hold one row per group."""

    pose: torch.Tensor
    proj: list[torch.Tensor]
    row: torch.Tensor | None = None  # [B] table row of each context row (rows repeat in groups); None: its own
    repeats: int = 1


@dataclass(frozen=True)
class RolloutCache:
    """Key/value cache of the temporal attention (the normalised key tokens of the last W steps per agent per
    layer, and their poses/times) plus everything ``step`` needs. Treat as opaque."""

    ctx: SceneContext
    layer_keys: list[torch.Tensor]  # per temporal layer [B, N, W', D]: the window's normalised key tokens
    key_pose: torch.Tensor  # [B, N, W', 3]
    key_time: torch.Tensor  # [B, N, W']
    key_valid: torch.Tensor  # [B, N, W']
    last_pose: torch.Tensor  # [B, N, 4]
    last_valid: torch.Tensor  # [B, N]
    t: int  # index of the last step in the cache
    z_emb: torch.Tensor  # [B, N, D]
    cond: torch.Tensor  # [B, N, D]
    n_map: int
    n_agent: int
    map_tables: MapKeyTables  # ctx's map/signal key table, normalised once (see Niva.map_key_tables)
    map_candidates: MapCandidates | None = None  # per-agent nearest-map-token lists (niva.model.neighbours)


# ================================================================================================ the model


class Niva(nn.Module):
    def __init__(self, cfg: NivaConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.agent_encoder = AgentEncoder(cfg)
        self.map_encoder = MapEncoder(cfg)
        self.signal_encoder = SignalEncoder(cfg)
        self.rel_temporal = RelativeEncoding(cfg)
        self.rel_map = RelativeEncoding(cfg)
        self.rel_agent = RelativeEncoding(cfg)
        self.rel_recognition = RelativeEncoding(cfg)
        self.intention = nn.Embedding(cfg.num_intentions, d)  # the learned codebook of z
        self.intention_logits = nn.Parameter(torch.zeros(cfg.num_intentions))  # log pi (normalised in use)
        self.intention_cond = (MapQueryHead(cfg, cfg.num_intentions) if cfg.intention_prior == "conditional"
                               else None)
        self.temporal = nn.ModuleList([TemporalBlock(cfg) for _ in range(cfg.n_temporal_layers)])
        self.ln_prior = nn.LayerNorm(d)
        self.head_mu_hat = nn.Linear(d, d)
        self.head_logvar_hat = nn.Linear(d, d)
        self.action_skip = nn.Linear(cfg.action_dim, d, bias=False)
        self.style_proj = nn.Linear(cfg.style_dim, d)
        self.blocks = nn.ModuleList([AdaptiveNormBlock(cfg) for _ in range(cfg.n_blocks)])
        self.ln_out = nn.LayerNorm(d)
        self.head_dlogvar = nn.Linear(d, d)
        # recognition q(b): one bidirectional temporal-attention layer summarised at t = T_h
        self.recog_query = nn.Parameter(torch.zeros(d))
        self.recog_ln = nn.LayerNorm(d)
        self.recog_attn = RelativeAttention(d, cfg.n_heads, cfg.dropout)
        self.recog_mlp = MLP(d, int(cfg.mlp_ratio * d), d, cfg.dropout)
        self.recog_out = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, 2 * cfg.style_dim))
        self.emission = LinearGaussianEmission(d, cfg.action_dim, cfg.emission_eps, cfg.emission_bias)
        self.register_buffer("action_scale", torch.tensor(cfg.action_scale, dtype=torch.float32), persistent=False)
        # agents the E-step gave each intention since the last dead-code check (cfg.intention_reset_every)
        self.register_buffer("intention_usage", torch.zeros(cfg.num_intentions), persistent=False)
        # the goal lever (niva.model.goals): built last, on a forked random stream, and initialised last, so every
        # other parameter draws exactly as without it
        self.goal_head = None
        self.goal_anchor = None  # [K, goal_dim]: the anchored form's per-intention displacement (goal_means)
        self.goal_dim = goal_dim(cfg.goal_end_speed)  # numbers per goal (niva.model.goals.goal_target)
        if cfg.estep_goal_weight > 0:
            with torch.random.fork_rng(devices=[]):
                self.goal_head = MapQueryHead(cfg, goal_head_outputs(cfg.num_intentions, cfg.goal_means,
                                                                     self.goal_dim))
            if cfg.goal_means == "anchored":
                self.goal_anchor = nn.Parameter(torch.zeros(cfg.num_intentions, self.goal_dim))
            self.register_buffer("goal_anchored", torch.zeros((), dtype=torch.bool))  # saved: a resume keeps it
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """DiT-style: the generic init (``_init_weights``) of every layer, then the layers that start at zero:
        adaLN-Zero's modulation (each block starts as the identity), the variance correction ``head_dlogvar``, the
        prior's action skip and the conditional intention prior's output layer (a uniform prior). The generic init
        draws for those layers too, so the random stream - every other parameter - is as if none started at zero."""
        self.apply(self._init_weights)
        zero = [*(blk.modulation[1] for blk in self.blocks), self.head_dlogvar, self.action_skip]
        if self.intention_cond is not None:
            zero.append(self.intention_cond.mlp.fc2)
        for layer in zero:
            nn.init.zeros_(layer.weight)
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02 if m.embedding_dim > 16 else 1.0)

    @torch.no_grad()
    def reset_dead_intentions(self, generator: torch.Generator | None = None) -> list[int]:
        """Restart every intention the E-step gave fewer than 1/(4K) of the agents since the last call as a
        perturbed copy of the most used one (its codebook row, global logit and conditional-prior output row), so
        the two split that code's agents between them; returns the restarted codes and clears the counts. Why: with
        a hard E-step a code that loses every agent early never gets a gradient again (measured on the shipped
        model: 92 % of the agents in one code, two codes never chosen)."""
        usage = self.intention_usage.clone()
        self.intention_usage.zero_()
        total = float(usage.sum())
        if total <= 0:
            return []
        K = self.cfg.num_intentions
        dead = [k for k in range(K) if float(usage[k]) < total / (4 * K)]
        src = int(usage.argmax())
        w = self.intention.weight
        scale = 0.3 * float(w[src].std()) + 1e-3
        for k in dead:
            w[k] = w[src] + torch.randn(w.shape[1], generator=generator).to(w) * scale
            self.intention_logits[k] = self.intention_logits[src]
            if self.intention_cond is not None:
                fc2 = self.intention_cond.mlp.fc2
                fc2.weight[k] = fc2.weight[src]
                fc2.bias[k] = fc2.bias[src]
            if self.goal_head is not None:  # the copy's goal starts a little off the source's, so they split
                gd = self.goal_dim
                fc2, nudge = self.goal_head.mlp.fc2, 0.1 * torch.randn(gd, generator=generator).to(w)
                # an intention's output rows: free, its mean and log-variance; anchored, its log-variance (after
                # the shared offset)
                first, width = (0, 2 * gd) if self.goal_anchor is None else (gd, gd)
                rows = slice(first + k * width, first + (k + 1) * width)
                src_rows = slice(first + src * width, first + (src + 1) * width)
                fc2.weight[rows] = fc2.weight[src_rows]
                fc2.bias[rows] = fc2.bias[src_rows]
                if self.goal_anchor is None:
                    fc2.bias[rows.start : rows.start + gd] += nudge
                else:
                    self.goal_anchor[k] = self.goal_anchor[src] + nudge
        return dead

    @torch.no_grad()
    def anchor_goals(self, batches: Iterable[NivaBatch]) -> int:
        """Start the goal head's K means apart: at the k-means centres (``niva.model.goals.kmeans_anchors``) of the
        goals in ``batches`` (the first training batches), as the output biases of the means (``goal_means="free"``)
        or as the anchors (``"anchored"``); marks the model anchored (a resumed run does not redo it). Returns the
        number of goals used (0: none, the head is left as it is). Why: a fresh head gives every intention nearly
        the same goal, and a hard E-step then hands every agent to one of them."""
        if self.goal_head is None:
            return 0
        goals = []
        for batch in batches:
            goal, ok = self._goal_target(batch, batch.pose, batch.valid)
            goals.append(goal[ok & batch.agent_mask])
        found = torch.cat(goals) if goals else torch.zeros(0, self.goal_dim)
        if len(found) == 0:
            return 0
        anchors = kmeans_anchors(found, self.cfg.num_intentions)
        if self.goal_anchor is not None:  # anchored: the anchors themselves (the shared offset starts at ~0)
            self.goal_anchor.copy_(anchors)
        else:  # free: the output biases of the means
            bias = self.goal_head.mlp.fc2.bias.view(self.cfg.num_intentions, 2, self.goal_dim)
            bias[:, 0] = anchors.to(bias)
        self.goal_anchored.fill_(True)
        return len(found)

    # ------------------------------------------------------------------------------------------ small helpers
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def intention_prior(self) -> torch.Tensor:
        """``log pi`` [K]."""
        return torch.log_softmax(self.intention_logits, dim=-1)

    def sample_intention(self, shape, generator: torch.Generator | None = None) -> torch.Tensor:
        """``z ~ Cat(pi)`` of ``shape`` (long)."""
        probs = self.intention_prior().exp().detach().cpu()
        n = int(math.prod(shape))
        z = torch.multinomial(probs, n, replacement=True, generator=generator)
        return z.reshape(shape).to(self.intention_logits.device)

    def normalise_action(self, action: torch.Tensor) -> torch.Tensor:
        return action / self.action_scale

    def denormalise_action(self, o: torch.Tensor) -> torch.Tensor:
        return o * self.action_scale

    @property
    def kinematic_space(self) -> bool:
        return self.cfg.action_space == "kinematic"

    def kinematic_mask(self, agent_type: torch.Tensor) -> torch.Tensor:
        """bool [B,N]: agents whose emitted observation is kinematic (none in the paper's displacement space)."""
        if not self.kinematic_space:
            return torch.zeros(agent_type.shape, dtype=torch.bool, device=agent_type.device)
        return is_kinematic(agent_type)

    def observation_scale(self, agent_type: torch.Tensor) -> torch.Tensor:
        """[B,N,4]: what an observation-space action is divided by (the kinematic dv has its own scale)."""
        scale = self.action_scale.expand(*agent_type.shape, -1)
        if not self.kinematic_space:
            return scale
        kin_scale = scale.clone()
        kin_scale[..., 0] = self.cfg.kinematic_dv_scale
        return torch.where(self.kinematic_mask(agent_type)[..., None], kin_scale, scale)

    def decode_action(self, o: torch.Tensor, agent_type: torch.Tensor, prev_dx: torch.Tensor | None = None,
                      constrain: bool = True) -> torch.Tensor:
        """One step's normalised observation ``o`` [..., B, N, 4] -> its physical action (m, rad, agent frame):
        the kinematic space adds the agent's last longitudinal step ``prev_dx`` [B, N] to the emitted dv. With
        ``constrain``, vehicles' / cyclists' steps are projected onto the motion constraints (no slip, curvature
        bound, no reversing beyond jitter: ``niva.model.actions.kinematic_action``); the sampler and the guided
        rollouts of fine-tuning decode through here, conditioned (observed) steps without ``constrain``."""
        phys = o * self.observation_scale(agent_type)
        if self.kinematic_space:
            if constrain:
                return kinematic_action(phys, prev_dx, self.kinematic_mask(agent_type), max_curvature(agent_type))
            dx = torch.where(self.kinematic_mask(agent_type), phys[..., 0] + prev_dx, phys[..., 0])
            return torch.cat([dx[..., None], phys[..., 1:]], dim=-1)
        if constrain:
            return kinematic_action(phys, torch.zeros_like(phys[..., 0]), is_kinematic(agent_type),
                                    max_curvature(agent_type))
        return phys

    def encode_action(self, action: torch.Tensor, agent_type: torch.Tensor,
                      prev_dx: torch.Tensor | None = None) -> torch.Tensor:
        """The inverse of ``decode_action`` without constraints: one step's physical action [B, N, 4] -> its
        normalised observation (for the posterior update of an observed step)."""
        if self.kinematic_space:
            dv = torch.where(self.kinematic_mask(agent_type), action[..., 0] - prev_dx, action[..., 0])
            action = torch.cat([dv[..., None], action[..., 1:]], dim=-1)
        return action / self.observation_scale(agent_type)

    def log_jacobian(self, agent_type: torch.Tensor | None = None) -> torch.Tensor:
        """``log |d o / d action|``: add to a normalised log-density to get it in physical units (m, rad); per
        agent [B,N] when ``agent_type`` is given (the kinematic space's units differ by type)."""
        if agent_type is None:
            return -torch.log(self.action_scale).sum()
        return -torch.log(self.observation_scale(agent_type)).sum(-1)

    def _clamp_logvar(self, lv: torch.Tensor) -> torch.Tensor:
        return lv.clamp(self.cfg.min_log_var, self.cfg.max_log_var)

    def _cond(self, z_emb: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        c = self.style_proj(b)
        return c + z_emb if self.cfg.adaln_intention else c

    def _z_emb(self, z: torch.Tensor) -> torch.Tensor:
        """Intention index [B,N] (long) or an embedding [B,N,D] -> embedding."""
        return self.intention(z) if z.dtype in (torch.long, torch.int32, torch.int64) else z

    # ------------------------------------------------------------------------------------------ encoders
    def encode_context(self, batch: NivaBatch) -> SceneContext:
        map_emb = self.map_encoder(batch.map_feat, batch.map_type)
        sig_emb = self.signal_encoder(batch.sig_state)  # [B, Ts, L, D]
        return SceneContext(
            map_emb=map_emb, map_pose=batch.map_pose, map_mask=batch.map_mask,
            sig_emb=sig_emb, sig_pose=batch.sig_pose, sig_valid=batch.sig_valid,
            size=batch.size, agent_type=batch.agent_type, agent_mask=batch.agent_mask, sig_state=batch.sig_state,
            lanes=lane_mask(batch.map_type, batch.map_mask), lane_speed=self._lane_speed(batch),
        )

    def _lane_speed(self, batch: NivaBatch) -> torch.Tensor | None:
        """The map tokens' speed-limit column [B,M] the lane features read (``cfg.speed_limit_features``), or None."""
        return batch.map_feat[..., -1] if self.cfg.speed_limit_features else None

    def _agent_tokens(self, pose, valid, ctx_size, agent_type, signals=None, t0: int = 0, lanes=None):
        """Tokens [B,N,T,D] of a pose sequence [B,N,T,4] (actions derived here, as in ``step``). ``signals``:
        ``(sig_pose [B,L,3], sig_state [B,Ts,L])`` and ``t0`` the absolute step of ``pose[:, :, 0]``, read by the
        leader features (``cfg.leader_features``); ``lanes``: ``(map_pose [B,M,3], lane mask [B,M], speed-limit
        column [B,M] or None)`` for the lane features (``cfg.lane_features``)."""
        actions, action_valid = world_to_actions(pose, valid)
        feats = agent_token_features(actions, action_valid, ctx_size[:, :, None, :], self.action_scale, self.cfg.dt)
        if self.cfg.leader_features:
            sig_pose, sig_state = signals if signals is not None else (None, None)
            feats = torch.cat([feats, context_features(pose, valid, ctx_size, sig_pose, sig_state, t0,
                                                       self.cfg.dt).to(feats.dtype)], dim=-1)
        if self.cfg.lane_features:
            feats = torch.cat([feats, lane_features(pose, valid, *lanes).to(feats.dtype)], dim=-1)
        return self.agent_encoder(feats, agent_type), actions, action_valid

    def _batch_tokens(self, batch: NivaBatch):
        """``_agent_tokens`` of a whole batch (its own signal states)."""
        return self._agent_tokens(batch.pose, batch.valid, batch.size, batch.agent_type,
                                  (batch.sig_pose, batch.sig_state),
                                  lanes=(batch.map_pose, lane_mask(batch.map_type, batch.map_mask),
                                         self._lane_speed(batch)))

    # ------------------------------------------------------------------------------------------ neighbours
    def _map_neighbours(self, ctx: SceneContext, q_xy, q_step, k, candidates: MapCandidates | None = None):
        """Indices [B,N,S,k] of the nearest map tokens and valid signal tokens at each query's step (``q_xy``
        [B,N,S,2], ``q_step`` [S] long), into the table ``[map tokens (M), signal tokens (Ts*L)]``, their mask and
        the next candidate lists: the full search, or with ``candidates`` (one step, the cached sampler) the same
        neighbours from fewer distances (``niva.model.neighbours``)."""
        map_xy, map_far = ctx.map_pose[..., :2].float(), padding_distance(ctx.map_mask)
        with torch.no_grad():
            if candidates is None:
                idx, mask = nearest_map_tokens(map_xy, map_far, ctx.sig_pose[..., :2].float(), ctx.sig_valid,
                                               q_xy.float(), q_step, k)
                return idx, mask, None
            Ts, L = ctx.sig_valid.shape[1], ctx.sig_valid.shape[2]
            s = min(max(int(q_step[0]), 0), Ts - 1)
            idx, mask, candidates = nearest_with_candidates(
                map_xy, map_far, ctx.sig_pose[..., :2].float(), padding_distance(ctx.sig_valid[:, s]),
                q_xy[:, :, 0].float(), ctx.map_pose.shape[1] + s * L, k, candidates)
        return idx[:, :, None], mask[:, :, None], candidates

    def _map_table(self, ctx: SceneContext, every: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """The key table ``[map tokens (M), signal tokens (Ts*L)]``: embeddings [B,R,D] and poses [B,R,3] (of every
        ``every``-th context row)."""
        map_emb, sig_emb = ctx.map_emb[::every], ctx.sig_emb[::every]
        B = map_emb.shape[0]
        Ts, L = ctx.sig_valid.shape[1:]
        table = torch.cat([map_emb, sig_emb.reshape(B, Ts * L, -1)], dim=1)
        sig_pose = ctx.sig_pose[::every, None].expand(B, Ts, L, 3).reshape(B, Ts * L, 3)
        return table, torch.cat([ctx.map_pose[::every], sig_pose], dim=1)

    def map_key_tables(self, ctx: SceneContext, repeats: int = 1) -> MapKeyTables:
        """``ctx``'s key table normalised for every adaptive-norm block (what ``step`` would otherwise redo each
        step for every rollout); ``repeats``: ctx rows come in consecutive groups of this many identical rows
        (then one table row per group)."""
        B = ctx.map_emb.shape[0]
        if B % repeats:
            raise ValueError(f"map_key_tables: {B} rows are not groups of repeats={repeats}")
        table, pose_table = self._map_table(ctx, repeats)
        row = None if repeats == 1 else torch.arange(B, device=table.device) // repeats
        return MapKeyTables(pose_table, [blk.project_map(table) for blk in self.blocks], row, repeats)

    def with_context(self, cache: RolloutCache, ctx: SceneContext) -> RolloutCache:
        """``cache`` continued on a new context ``ctx`` of the same rows (other signal states from some step on, as
        the harness hands them over): its map key tables are rebuilt from ``ctx``."""
        return replace(cache, ctx=ctx, map_tables=self.map_key_tables(ctx, cache.map_tables.repeats))

    def _map_candidates(self, ctx: SceneContext, q_xy: torch.Tensor, n_map: int) -> MapCandidates:
        """Candidate lists for the cached step's exact neighbour search, anchored at ``q_xy`` [B,N,2]."""
        with torch.no_grad():
            return build_candidates(ctx.map_pose[..., :2].float(), padding_distance(ctx.map_mask), q_xy.float(), n_map)

    def _map_keys(self, ctx: SceneContext, q_pose, q_time, q_step, n_map, tables: MapKeyTables | None = None,
                  candidates: MapCandidates | None = None):
        """Map/signal key table [B,R,D] (None when ``tables`` are given: the blocks then read ``tables.proj``),
        neighbour indices [B,N,S,k], relative encodings and mask for queries [B,N,S,3]; and the next candidate
        lists when ``candidates`` (one step, the cached sampler) are given."""
        idx, mask, candidates = self._map_neighbours(ctx, q_pose[..., :2], q_step, n_map, candidates)
        if tables is None:
            table, pose_table, row = *self._map_table(ctx), None
        else:
            table, pose_table, row = None, tables.pose, tables.row
        k_pose = gather_rows(pose_table, idx, row)
        rel = self.rel_map(relative_geometry(q_pose, q_time, k_pose, None))
        return (table, idx, rel, mask), candidates

    def _agent_keys(self, mu_hat, q_pose, q_valid, q_time, n_agent):
        """The ``n_agent`` nearest other valid agents at the same step: key table [B,N*S,D] (their mu_hat),
        indices [B,N,S,k] into it, relative encodings, mask."""
        B, N, S, D = mu_hat.shape
        k = min(n_agent, N - 1)
        if k <= 0:  # a lone agent: one masked dummy key (every parameter still takes part, as DDP wants)
            idx = torch.zeros(B, N, S, 1, dtype=torch.long, device=mu_hat.device)
            rel = self.rel_agent(mu_hat.new_zeros(B, N, S, 1, 3))
            return mu_hat.reshape(B, N * S, D), idx, rel, torch.zeros_like(idx, dtype=torch.bool)
        with torch.no_grad():
            flat, mask = nearest_agents(q_pose[..., :2].float(), q_valid, k)
        k_pose = gather_rows(q_pose.reshape(B, N * S, 3), flat)
        rel = self.rel_agent(relative_geometry(q_pose, q_time, k_pose, None))
        return mu_hat.reshape(B, N * S, D), flat, rel, mask

    # ------------------------------------------------------------------------------------------ temporal stack
    def _temporal_keys(self, pose3, valid, time):
        """Window indices [T, W], relative encodings [B,N,T,W,D] and masks [B,N,T,W] of the temporal attention
        (independent of z, so the E-step computes them once for all K intentions)."""
        B, N, T, _ = pose3.shape
        W = min(self.cfg.temporal_window, T)
        steps = torch.arange(T, device=pose3.device)
        widx = steps[:, None] - (W - 1) + torch.arange(W, device=pose3.device)[None, :]  # [T, W], last = t itself
        in_range = widx >= 0
        widx = widx.clamp(min=0)
        k_pose = pose3[:, :, widx]  # [B,N,T,W,3]
        k_time = time[widx]  # [T, W]
        mask = in_range[None, None] & valid[:, :, widx] & valid[..., None]
        rel = self.rel_temporal(relative_geometry(pose3, time.expand(B, N, T), k_pose, k_time.expand(B, N, T, W)))
        return widx, rel, mask

    def _temporal(self, x, pose3, valid, time, z_emb, record: bool = False, keys=None):
        """Causal windowed temporal blocks over full sequences. ``x`` [B,N,T,D] -> (h [B,N,T,D], per-layer key
        inputs if ``record``). ``keys``: precomputed ``_temporal_keys``."""
        widx, rel, mask = self._temporal_keys(pose3, valid, time) if keys is None else keys
        x = x + z_emb[:, :, None, :]
        recorded = []

        def keys_fn(xn):
            if record:
                recorded.append(xn)
            return xn[:, :, widx], rel, mask

        for blk in self.temporal:
            if self.cfg.grad_checkpoint and self.training and torch.is_grad_enabled():
                x = checkpoint(blk, x, keys_fn, use_reentrant=False)
            else:
                x = blk(x, keys_fn)
        return x, recorded

    def _current_action(self, pose, valid):
        """The normalised action into each step [B,N,T,4] (zero where unknown): the prior's linear skip input."""
        a, av = world_to_actions(pose, valid)
        return self.normalise_action(a) * av[..., None]

    def _prior_heads(self, h, current_action):
        """``mu_hat = W LN(h) + P o_t`` [choice]: a linear skip from the step's own action (zero-initialised), so
        "keep doing what you did" is one linear map away instead of passing through the LayerNorms."""
        hn = self.ln_prior(h)
        mu_hat = self.head_mu_hat(hn) + self.action_skip(current_action.to(hn.dtype))
        return mu_hat, self._clamp_logvar(self.head_logvar_hat(hn))

    def _closed_loop(self, ctx, mu_hat, logvar_hat, pose3, valid, time, steps, cond, n_map, n_agent,
                     tables: MapKeyTables | None = None, candidates: MapCandidates | None = None):
        """Adaptive-norm blocks for queries [B,N,S,...]: -> (mu, logvar, next map candidates or None).
        ``tables``: ``map_key_tables(ctx)`` when precomputed, ``candidates``: map-neighbour candidate lists (both:
        the cached sampler)."""
        map_keys, candidates = self._map_keys(ctx, pose3, time, steps, n_map, tables, candidates)
        agent_keys = self._agent_keys(mu_hat, pose3, valid, time, n_agent)
        c = cond[:, :, None, :]
        mu = mu_hat
        for i, blk in enumerate(self.blocks):
            args = (mu, c, *map_keys, *agent_keys)
            if self.cfg.grad_checkpoint and self.training and torch.is_grad_enabled():
                mu = checkpoint(blk, *args, use_reentrant=False)
            else:
                mu = blk(*args, map_proj=None if tables is None else tables.proj[i],
                         map_row=None if tables is None else tables.row)
        logvar = self._clamp_logvar(logvar_hat + self.head_dlogvar(self.ln_out(mu)))
        return mu, logvar, candidates

    # ------------------------------------------------------------------------------------------ full pass
    def predict(self, batch: NivaBatch, z: torch.Tensor, b: torch.Tensor, n_map: int | None = None,
                n_agent: int | None = None, ctx: SceneContext | None = None,
                open_loop_only: bool = False) -> Prediction:
        """Teacher-forced predictions at every step: ``Prediction`` fields [B,N,T,D], step t predicts t+1."""
        n_map = self.cfg.n_map if n_map is None else n_map
        n_agent = self.cfg.n_agent if n_agent is None else n_agent
        ctx = self.encode_context(batch) if ctx is None else ctx
        x, _, _ = self._batch_tokens(batch)
        return self._predict_tokens(ctx, x, batch.pose, batch.valid, self._z_emb(z), b, n_map, n_agent, open_loop_only)

    def _predict_tokens(self, ctx, x, pose, valid, z_emb, b, n_map, n_agent, open_loop_only=False):
        B, N, T, _ = x.shape
        time = torch.arange(T, device=x.device, dtype=x.dtype) * self.cfg.dt
        pose3 = pose[..., [0, 1, 3]]
        h, _ = self._temporal(x, pose3, valid, time, z_emb)
        mu_hat, lv_hat = self._prior_heads(h, self._current_action(pose, valid))
        if open_loop_only:
            return Prediction(mu_hat, lv_hat.exp(), mu_hat, lv_hat.exp())
        steps = torch.arange(T, device=x.device)
        mu, lv, _ = self._closed_loop(ctx, mu_hat, lv_hat, pose3, valid, time.expand(B, N, T), steps,
                                      self._cond(z_emb, b), n_map, n_agent)
        return Prediction(mu, lv.exp(), mu_hat, lv_hat.exp())

    # ------------------------------------------------------------------------------------------ incremental
    def init_cache(self, ctx: SceneContext, pose: torch.Tensor, valid: torch.Tensor, z: torch.Tensor, b: torch.Tensor,
                   n_map: int | None = None, n_agent: int | None = None,
                   repeats: int = 1) -> tuple[Prediction, RolloutCache]:
        """Encode the history ``pose`` [B,N,Th,4] / ``valid`` [B,N,Th]; return the prediction of step Th (fields
        [B,N,D]) and the cache for ``step``. ``repeats``: the caller's promise that the rows come in consecutive
        groups of this many with the same history and context (the rollouts of one scene, which differ only in
        ``z`` and ``b``), so the history's temporal relative encodings and the map key tables are computed (and
        kept) once per group."""
        n_map = self.cfg.n_map if n_map is None else n_map
        n_agent = self.cfg.n_agent if n_agent is None else n_agent
        B, N, T, _ = pose.shape
        z_emb = self._z_emb(z)
        x, _, _ = self._agent_tokens(pose, valid, ctx.size, ctx.agent_type, (ctx.sig_pose, ctx.sig_state),
                                     lanes=(ctx.map_pose, ctx.lanes, ctx.lane_speed))
        time = torch.arange(T, device=x.device, dtype=x.dtype) * self.cfg.dt
        pose3 = pose[..., [0, 1, 3]]
        keys = None
        if repeats > 1:
            if B % repeats:
                raise ValueError(f"init_cache: {B} rows are not groups of repeats={repeats}")
            widx, rel, mask = self._temporal_keys(pose3[::repeats], valid[::repeats], time)
            keys = (widx, rel.repeat_interleave(repeats, dim=0), mask.repeat_interleave(repeats, dim=0))
        h, recorded = self._temporal(x, pose3, valid, time, z_emb, record=True, keys=keys)
        W = self.cfg.temporal_window
        h_last = h[:, :, -1:]
        mu_hat, lv_hat = self._prior_heads(h_last, self._current_action(pose, valid)[:, :, -1:])
        cond = self._cond(z_emb, b)
        steps = torch.tensor([T - 1], device=x.device)
        tables = self.map_key_tables(ctx, repeats)
        mu, lv, _ = self._closed_loop(ctx, mu_hat, lv_hat, pose3[:, :, -1:], valid[:, :, -1:],
                                      time[-1:].expand(B, N, 1), steps, cond, n_map, n_agent, tables)
        cache = RolloutCache(
            ctx=ctx, layer_keys=[r[:, :, -W:] for r in recorded], key_pose=pose3[:, :, -W:],
            key_time=time[-W:].expand(B, N, -1), key_valid=valid[:, :, -W:], last_pose=pose[:, :, -1],
            last_valid=valid[:, :, -1], t=T - 1, z_emb=z_emb, cond=cond, n_map=n_map, n_agent=n_agent,
            map_tables=tables,
            # CPU only: on a GPU the full search is one parallel kernel, and the candidates' bound check would
            # force a host-device sync every step
            map_candidates=self._map_candidates(ctx, pose3[:, :, -1, :2], n_map) if pose.device.type == "cpu" else None,
        )
        return Prediction(mu[:, :, 0], lv[:, :, 0].exp(), mu_hat[:, :, 0], lv_hat[:, :, 0].exp()), cache

    def step(self, cache: RolloutCache, pose: torch.Tensor, valid: torch.Tensor) -> tuple[Prediction, RolloutCache]:
        """Append one step (world ``pose`` [B,N,4], ``valid`` [B,N]) and predict the next one (fields [B,N,D])."""
        cfg = self.cfg
        W = cfg.temporal_window
        t = cache.t + 1
        B, N, _ = pose.shape
        seq_pose = torch.stack([cache.last_pose, pose], dim=2)
        seq_valid = torch.stack([cache.last_valid, valid], dim=2)
        x, _, _ = self._agent_tokens(seq_pose, seq_valid, cache.ctx.size, cache.ctx.agent_type,
                                     (cache.ctx.sig_pose, cache.ctx.sig_state), t0=cache.t,
                                     lanes=(cache.ctx.map_pose, cache.ctx.lanes, cache.ctx.lane_speed))
        x = x[:, :, 1:]  # [B,N,1,D]
        pose3 = pose[:, :, None][..., [0, 1, 3]]
        time = torch.full((B, N, 1), t * cfg.dt, device=pose.device, dtype=x.dtype)
        key_pose = torch.cat([cache.key_pose, pose3], dim=2)[:, :, -W:]
        key_time = torch.cat([cache.key_time, time], dim=2)[:, :, -W:]
        key_valid = torch.cat([cache.key_valid, valid[:, :, None]], dim=2)[:, :, -W:]
        rel = self.rel_temporal(relative_geometry(pose3, time, key_pose[:, :, None], key_time[:, :, None]))
        mask = (key_valid & valid[:, :, None])[:, :, None]  # [B,N,1,W]
        new_keys = []
        x = x + cache.z_emb[:, :, None]
        for layer, blk in enumerate(self.temporal):
            def keys_fn(xn, layer=layer):
                k = torch.cat([cache.layer_keys[layer], xn], dim=2)[:, :, -W:]
                new_keys.append(k)
                return k[:, :, None], rel, mask
            x = blk(x, keys_fn)
        mu_hat, lv_hat = self._prior_heads(x, self._current_action(seq_pose, seq_valid)[:, :, 1:])
        steps = torch.tensor([t], device=pose.device)
        mu, lv, candidates = self._closed_loop(cache.ctx, mu_hat, lv_hat, pose3, valid[:, :, None], time, steps,
                                               cache.cond, cache.n_map, cache.n_agent, cache.map_tables,
                                               cache.map_candidates)
        cache = replace(cache, layer_keys=new_keys, key_pose=key_pose, key_time=key_time, key_valid=key_valid,
                        last_pose=pose, last_valid=valid, t=t, map_candidates=candidates)
        return Prediction(mu[:, :, 0], lv[:, :, 0].exp(), mu_hat[:, :, 0], lv_hat[:, :, 0].exp()), cache

    # ------------------------------------------------------------------------------------------ recognition
    def _recognition_index(self, batch: NivaBatch) -> torch.Tensor:
        """Summary step per agent [B,N]: T_h - 1 (the current index) if valid there, else its nearest valid step."""
        B, N, T = batch.valid.shape
        now = batch.current_index.clamp(max=T - 1)[:, None, None]
        steps = torch.arange(T, device=batch.valid.device)[None, None]
        gap = torch.where(batch.valid, (steps - now).abs(), torch.full_like(steps.expand(B, N, T), 10**6))
        return gap.argmin(dim=-1)

    def infer_style(self, batch: NivaBatch, tokens: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``q(b) = N(mean, diag exp(log_var))`` [B,N,Sb] from one non-causal temporal-attention layer over the whole
        trajectory, queried at t = T_h (the current index)."""
        if tokens is None:
            tokens, _, _ = self._batch_tokens(batch)
        B, N, T, D = tokens.shape
        ti = self._recognition_index(batch)  # [B,N]
        q_tok = tokens.gather(2, ti[..., None, None].expand(B, N, 1, D))[:, :, 0]
        pose3 = batch.pose[..., [0, 1, 3]]
        q_pose = pose3.gather(2, ti[..., None, None].expand(B, N, 1, 3))[:, :, 0]
        time = torch.arange(T, device=tokens.device, dtype=tokens.dtype) * self.cfg.dt
        q_time = time[ti]
        rel = self.rel_recognition(relative_geometry(q_pose, q_time, pose3, time.expand(B, N, T)))
        x = self.recog_attn(self.recog_ln(q_tok) + self.recog_query, self.recog_ln(tokens), rel,
                           batch.valid)
        x = x + self.recog_mlp(x)
        mean, log_var = self.recog_out(x).chunk(2, dim=-1)
        return mean, self._clamp_logvar(log_var)

    def _open_loop_loglik(self, batch: NivaBatch, tokens, target, target_valid):
        """[B,N,K]: sum over the agent's future steps (all valid steps if it has no future) of
        ``log N(o_t; A mu_hat_k, A diag var_hat_k A^T + eps^2 I)`` for each intention k."""
        B, N, T, _ = tokens.shape
        steps = torch.arange(T, device=tokens.device)
        future = target_valid & (steps[None, None] >= batch.current_index[:, None, None])
        w = torch.where(future.any(-1, keepdim=True), future, target_valid).float()
        pose3 = batch.pose[..., [0, 1, 3]]
        time = torch.arange(T, device=tokens.device, dtype=tokens.dtype) * self.cfg.dt
        keys = self._temporal_keys(pose3, batch.valid, time)
        current = self._current_action(batch.pose, batch.valid)
        out = []
        for k in range(self.cfg.num_intentions):
            z = self.intention.weight[k].expand(B, N, -1)
            h, _ = self._temporal(tokens, pose3, batch.valid, time, z, keys=keys)
            mu_hat, lv_hat = self._prior_heads(h, current)
            lp = self.emission.log_prob(target, mu_hat, lv_hat.exp())
            out.append((lp * w).sum(-1))
        return torch.stack(out, dim=-1)

    @torch.no_grad()
    def intention_log_likelihood(self, batch: NivaBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """``(ll [B,N,K], seen [B,N])``: the open-loop log-likelihood of each agent's logged future under each
        intention (the E-step's scores before prior and goal; dropout off), and the agents that have a target.
        What the E-step margins of ``bench/latent_visibility.py`` are made of."""
        with self._eval_mode():
            tokens, actions, action_valid = self._batch_tokens(batch)
            target, target_valid = self._targets(actions, action_valid, batch.agent_type)
            ll = self._open_loop_loglik(batch, tokens, target, target_valid)
        return ll, batch.agent_mask & target_valid.any(-1)

    @torch.no_grad()
    def infer_intention(self, batch: NivaBatch) -> torch.Tensor:
        """``q(z)`` [B,N,K] of ``batch`` as training forms it (dropout off): the E-step, with a labelled batch's
        weak intention labels put in (``labelled_posterior``; a batch without labels gets the E-step alone)."""
        with self._eval_mode():
            tokens, actions, action_valid = self._batch_tokens(batch)
            target, target_valid = self._targets(actions, action_valid, batch.agent_type)
            return self.labelled_posterior(batch, self.estep_intention(batch, tokens, target, target_valid))

    @torch.no_grad()
    def estep_intention(self, batch: NivaBatch, tokens: torch.Tensor, target: torch.Tensor,
                        target_valid: torch.Tensor, log_prior: torch.Tensor | None = None,
                        goal_ll: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """``q(z)`` [B,N,K] (spec section 6): the softmax over intentions of the open-loop log-likelihood of the
        targets (dropout off; times ``cfg.estep_likelihood_weight``, 1 = the spec, 0 leaves it out), plus
        ``log p(z)`` with ``cfg.estep_use_prior`` (``log_prior`` [B,N,K] when the caller has it, else computed
        here), plus ``cfg.estep_goal_weight`` times the goal's log-density under each
        intention where the agent has a goal (``goal_ll``: ``goal_log_likelihood``'s pair when the caller has it).
        One definition for training (``loss``) and inference."""
        with self._eval_mode():
            B, N = batch.agent_mask.shape
            weight = self.cfg.estep_likelihood_weight
            ll = weight * self._open_loop_loglik(batch, tokens.detach(), target, target_valid) if weight > 0 else \
                tokens.new_zeros(B, N, self.cfg.num_intentions)
            prior_needed = self.cfg.estep_use_prior and log_prior is None and self.intention_cond is not None
            goal_needed = self.goal_head is not None and goal_ll is None
            query = self.map_query(batch, tokens=tokens) if prior_needed or goal_needed else None
            if self.cfg.estep_use_prior:
                ll = ll + (self.intention_log_prior(batch, tokens=tokens, query=query) if log_prior is None
                           else log_prior.detach())
            if self.goal_head is not None:
                g_ll, ok = self.goal_log_likelihood(batch, tokens=tokens, query=query) if goal_ll is None else goal_ll
                ll = ll + self.cfg.estep_goal_weight * torch.where(ok[..., None], g_ll.detach(), 0.0)
        return torch.softmax(ll.float(), dim=-1)

    def labelled_posterior(self, batch: NivaBatch, q_z: torch.Tensor) -> torch.Tensor:
        """``q_z`` [B,N,K] with the weak intention labels (``cfg.intention_labels``, ``batch.intention_label``):
        a labelled agent's q(z) is one-hot on its manoeuvre's code, the others keep the E-step's. Unchanged under
        "none" (the paper) or for a batch without labels (validation, sampling)."""
        labels = batch.intention_label
        if self.cfg.intention_labels == "none" or labels is None:
            return q_z
        onehot = F.one_hot(labels.clamp(min=0), q_z.shape[-1]).to(q_z.dtype)
        return torch.where((labels >= 0)[..., None], onehot, q_z)

    @contextmanager
    def _eval_mode(self) -> Iterator[None]:
        """Dropout off inside, the caller's train/eval mode restored after."""
        was = self.training
        self.train(False)
        try:
            yield
        finally:
            self.train(was)

    def _prior_index(self, batch: NivaBatch) -> torch.Tensor:
        """[B,N]: the last valid step at or before the current index (else the first valid step): what the
        conditional intention prior reads, never a step after "now" for an agent seen by then."""
        B, N, T = batch.valid.shape
        now = batch.current_index.clamp(max=T - 1)[:, None, None]
        steps = torch.arange(T, device=batch.valid.device)[None, None].expand(B, N, T)
        before = batch.valid & (steps <= now)
        last_before = torch.where(before, steps, torch.full_like(steps, -1)).amax(-1)
        first = torch.where(batch.valid, steps, torch.full_like(steps, T)).amin(-1).clamp(max=T - 1)
        return torch.where(last_before >= 0, last_before, first)

    def map_query(self, batch: NivaBatch, ctx: SceneContext | None = None,
                  tokens: torch.Tensor | None = None) -> MapQuery:
        """What a ``MapQueryHead`` reads: each agent's token at ``_prior_index`` and its nearest map/signal tokens
        there. One search serves both heads (the conditional prior and the goal head) of a batch."""
        B, N = batch.agent_mask.shape
        ctx = self.encode_context(batch) if ctx is None else ctx
        if tokens is None:
            tokens, _, _ = self._batch_tokens(batch)
        D = tokens.shape[-1]
        ti = self._prior_index(batch)
        tok = tokens.gather(2, ti[..., None, None].expand(B, N, 1, D))[:, :, 0]
        pose3 = batch.pose[..., [0, 1, 3]].gather(2, ti[..., None, None].expand(B, N, 1, 3))
        time = (ti.to(tokens.dtype) * self.cfg.dt)[..., None]
        step = batch.current_index[:1].clamp(max=ctx.sig_valid.shape[1] - 1)
        (table, idx, rel, mask), _ = self._map_keys(ctx, pose3, time, step, self.cfg.n_map)
        return MapQuery(tok, table, idx, rel, mask)

    def intention_log_prior(self, batch: NivaBatch, ctx: SceneContext | None = None,
                            tokens: torch.Tensor | None = None, query: MapQuery | None = None) -> torch.Tensor:
        """``log p(z)`` per agent [B,N,K]: the paper's global ``log pi`` broadcast, or the conditional prior
        ``log p(z | O_<=Th, M)`` (``intention_prior="conditional"``). ``query``: ``map_query``'s, when the
        caller has it."""
        B, N = batch.agent_mask.shape
        if self.intention_cond is None:
            return self.intention_prior().expand(B, N, -1)
        logits = self.intention_cond(*(query or self.map_query(batch, ctx, tokens)))
        return torch.log_softmax(logits.float(), dim=-1)

    def goal_log_likelihood(self, batch: NivaBatch, ctx: SceneContext | None = None,
                            tokens: torch.Tensor | None = None, goal_pose: torch.Tensor | None = None,
                            goal_valid: torch.Tensor | None = None,
                            query: MapQuery | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log N(goal; m_k, v_k) [B,N,K], has_goal [B,N])`` of the goal head (``niva.model.goals``): where each
        agent ends up (``goal_pose`` / ``goal_valid`` [B,N,T,4] / [B,N,T], default the batch's own) under each
        intention, from what it has seen by "now". Needs ``estep_goal_weight > 0``."""
        if self.goal_head is None:
            raise ValueError("goal_log_likelihood needs a model with a goal head (estep_goal_weight > 0)")
        pose = batch.pose if goal_pose is None else goal_pose
        valid = batch.valid if goal_valid is None else goal_valid
        goal, ok = self._goal_target(batch, pose, valid)
        ok = ok & batch.agent_mask
        out = self.goal_head(*(query or self.map_query(batch, ctx, tokens)))
        return goal_log_likelihood(goal, *goal_components(out, self.goal_anchor, self.goal_dim)), ok

    def _goal_target(self, batch: NivaBatch, pose: torch.Tensor, valid: torch.Tensor):
        """``goals.goal_target`` of ``pose`` / ``valid`` from each agent's summary step, in this config's form."""
        return goal_target(pose, valid, self._prior_index(batch), batch.current_index,
                           end_speed=self.cfg.goal_end_speed, dt=self.cfg.dt)

    def observations(self, actions, action_valid, agent_type, prev_actions=None, prev_valid=None):
        """Normalised observation-space actions [B,N,T,4] and validity: the displacement actions as they are, or
        for kinematic agents the change of the longitudinal step (``niva.model.actions.kinematic_observation``;
        ``prev_actions``: the actions actually taken, when ``actions`` are recovery targets)."""
        if self.kinematic_space:
            actions, action_valid = kinematic_observation(actions, action_valid, self.kinematic_mask(agent_type),
                                                          prev_actions, prev_valid)
        return actions / self.observation_scale(agent_type)[:, :, None], action_valid

    def _targets(self, actions, action_valid, agent_type, prev_actions=None, prev_valid=None):
        """Normalised next-step observations: ``target[t] = o_{t+1}`` [B,N,T,4] and validity (the last step has
        none)."""
        o, action_valid = self.observations(actions, action_valid, agent_type, prev_actions, prev_valid)
        target = torch.cat([o[:, :, 1:], torch.zeros_like(o[:, :, :1])], dim=2)
        tv = torch.cat([action_valid[:, :, 1:], torch.zeros_like(action_valid[:, :, :1])], dim=2)
        return target, tv

    # ------------------------------------------------------------------------------------------ training loss
    def loss(self, batch: NivaBatch, n_map: int | None = None, n_agent: int | None = None,
             sample_style: bool = True, target_pose: torch.Tensor | None = None,
             target_valid: torch.Tensor | None = None,
             style_free_bits: float | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Variational-EM objective (spec section 6) per valid agent-step: ``(NLL + KL_z + KL_b) / #steps``.

        E-step (no grad, dropout off): q(z) from the open-loop marginal likelihood (with the goal lever, plus the
        weighted goal density), k* = argmax; q(b) by the recognition layer, ``b = m + sqrt(v) * eps``
        (``sample_style=False`` uses the mean); ``style_free_bits`` overrides ``cfg.style_free_bits`` (the
        fine-tuning stage passes 0 where ``cfg.style_free_bits_in_finetune`` is off). With ``estep_goal_weight``
        w > 0 the loss adds ``w * -log N(goal; m_k*, v_k*)`` per agent with a goal (the goal head's M-step). Logs
        (floats, detached): ``nll`` (closed-loop, nats per agent-step, physical units), ``nll_open``, ``kl_z`` and
        ``kl_b`` (per agent), ``loss``, ``steps`` and ``agents`` (counts), ``nll_future`` (steps after the current
        index); with the goal lever ``goal_nll`` (per agent with a goal, scaled goal units) and ``goal_agents``.
        """
        n_map = self.cfg.n_map if n_map is None else n_map
        n_agent = self.cfg.n_agent if n_agent is None else n_agent
        ctx = self.encode_context(batch)
        tokens, actions, action_valid = self._batch_tokens(batch)
        if target_pose is None:
            target, tv = self._targets(actions, action_valid, batch.agent_type)
        else:  # closed-loop fine-tuning: from each (simulated) state, the step back onto the logged next pose
            rec, rec_valid = recovery_actions(batch.pose, batch.valid, target_pose, target_valid)
            target, tv = self._targets(rec, rec_valid, batch.agent_type, actions, action_valid)
        query = self.map_query(batch, ctx, tokens) if self.intention_cond is not None or self.goal_head is not None \
            else None
        log_prior = self.intention_log_prior(batch, ctx, tokens, query)  # [B,N,K]
        goal_ll = None
        if self.goal_head is not None:  # the goal of the log (fine-tuning) or of the batch itself
            goal_ll = self.goal_log_likelihood(batch, ctx, tokens, target_pose, target_valid, query)
        q_z = self.labelled_posterior(batch, self.estep_intention(batch, tokens, target, tv, log_prior, goal_ll))
        k_star = q_z.argmax(dim=-1)
        # q(b), reparameterised
        m, lv = self.infer_style(batch, tokens)
        b = m + torch.randn_like(m) * (0.5 * lv).exp() if sample_style else m
        pred = self._predict_tokens(ctx, tokens, batch.pose, batch.valid, self.intention(k_star), b, n_map, n_agent)
        lp = self.emission.log_prob(target, pred.mu, pred.var)  # [B,N,T]
        w = tv.float()
        n_steps = w.sum().clamp(min=1.0)
        agents = (tv.any(-1) & batch.agent_mask).float()
        n_agents = agents.sum().clamp(min=1.0)
        nll_sum = -(lp * w).sum()
        kl_z = (kl_categorical(q_z, log_prior.float()) * agents).sum()
        kl_b_agent = kl_diag_gaussian_std_normal(m.float(), lv.float())
        kl_b = (kl_b_agent * agents).sum()
        free = self.cfg.style_free_bits if style_free_bits is None else style_free_bits
        kl_b_cost = kl_b if free <= 0 else (kl_b_agent.clamp(min=free) * agents).sum()
        if self.training and self.cfg.intention_reset_every > 0:
            self.intention_usage += torch.bincount(k_star[agents.bool()], minlength=self.cfg.num_intentions).to(
                self.intention_usage)
        loss = (nll_sum + kl_z + kl_b_cost) / n_steps
        goal_nll = None
        if goal_ll is not None:  # the M-step of the goal head: the assigned intention's goal density
            g_ll, has_goal = goal_ll
            goal_nll = -(g_ll.gather(-1, k_star[..., None])[..., 0] * has_goal.float()).sum()
            loss = loss + self.cfg.estep_goal_weight * goal_nll / n_steps
        lp_open = None
        if self.cfg.open_loop_nll_weight > 0:
            lp_open = self.emission.log_prob(target, pred.mu_hat, pred.var_hat)
            loss = loss - self.cfg.open_loop_nll_weight * (lp_open * w).sum() / n_steps
        with torch.no_grad():
            jac = self.log_jacobian(batch.agent_type)[:, :, None]  # [B,N,1]: to physical units
            steps = torch.arange(target.shape[2], device=w.device)
            fut = w * (steps[None, None] >= batch.current_index[:, None, None]).float()
            if lp_open is None:
                lp_open = self.emission.log_prob(target, pred.mu_hat, pred.var_hat)
            logs = {
                "loss": loss.detach(),
                "nll": -((lp + jac) * w).sum() / n_steps,
                "nll_open": -((lp_open + jac) * w).sum() / n_steps,
                "nll_future": -((lp + jac) * fut).sum() / fut.sum().clamp(min=1.0),
                "kl_z": kl_z / n_agents,
                "kl_b": kl_b / n_agents,
                "steps": w.sum(),
                "future_steps": fut.sum(),
                "agents": agents.sum(),
            }
            if goal_nll is not None:
                logs["goal_nll"] = goal_nll / goal_ll[1].float().sum().clamp(min=1.0)
                logs["goal_agents"] = goal_ll[1].float().sum()
        return loss, {k: v.detach().float() for k, v in logs.items()}

    def forward(self, batch: NivaBatch, **kwargs) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``loss`` (so DistributedDataParallel's hooks run)."""
        return self.loss(batch, **kwargs)

    # ------------------------------------------------------------------------------------------ reporting
    def parameter_counts(self) -> dict[str, int]:
        """Parameters per top-level module (the intention prior logits under ``intention``)."""
        out: dict[str, int] = {}
        for name, p in self.named_parameters():
            key = name.split(".")[0]
            key = "intention" if key in ("intention_logits", "intention_cond") else key
            key = "goal_head" if key == "goal_anchor" else key
            key = "recognition" if key.startswith("recog") else key
            key = "closed_loop_heads" if key in ("ln_out", "head_dlogvar", "style_proj") else key
            key = "prior_heads" if key in ("ln_prior", "head_mu_hat", "head_logvar_hat", "action_skip") else key
            out[key] = out.get(key, 0) + p.numel()
        return out
