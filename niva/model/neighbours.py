"""Nearest-neighbour search of the model's attention: map/signal tokens (a full search over every token, and the
cached sampler's exact per-step search from candidate lists) and agent-to-agent.

Why candidate lists: at every 10 Hz step each agent of each rollout attends to its ``k`` nearest map/signal tokens.
Searching all ``M`` map tokens (distance matrix + top-k over ``M``) was the largest rollout-proportional cost of a
CPU step, although an agent moves at most a couple of metres per step. So each agent keeps the ``C`` nearest map
tokens seen from an *anchor* position and the radius ``r`` (the distance of the farthest of them from the anchor:
every other map token is at least ``r`` from it). At a new position ``p`` with ``delta = |p - anchor|`` every
non-candidate is at least ``r - delta`` away; so if the ``k``-th nearest of (candidates + signal tokens) is closer
than that, it IS the exact top-k over all tokens. Agents for which the bound fails are searched in full and get a
fresh candidate list anchored at ``p``. Signal tokens (few, and valid per step) are always searched in full.

The candidate search equals the full search (``nearest_map_tokens``) up to the order of exact distance ties, which
the attention does not see (it sums over keys). Pure functions over tensors (float32 coordinates; callers run them
under ``torch.no_grad``); no model parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class MapCandidates:
    """Per query row [B, N]: ``idx`` [B,N,C] candidate map-token indices (into the M map tokens), ``far`` [B,N,C]
    0 for a real token / +inf for padding, ``anchor`` [B,N,2] where they were found, ``radius`` [B,N] (+inf when
    the candidates are every map token of the scene: then the bound never fails)."""

    idx: torch.Tensor
    far: torch.Tensor
    anchor: torch.Tensor
    radius: torch.Tensor


def padding_distance(mask: torch.Tensor) -> torch.Tensor:
    """0 where ``mask`` (a real token), +inf elsewhere (float32): added to distances, it keeps padding out of a
    top-k (a broadcast ``masked_fill`` of the distance matrix is ~50x slower on a CPU)."""
    return torch.zeros(mask.shape, device=mask.device).masked_fill(~mask, float("inf"))


def nearest_map_tokens(map_xy: torch.Tensor, map_far: torch.Tensor, sig_xy: torch.Tensor, sig_valid: torch.Tensor,
                       q_xy: torch.Tensor, q_step: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The full search: the ``k`` nearest of the map tokens and the signal tokens valid at each query's step.

    ``map_xy`` [B,M,2] / ``map_far`` [B,M] (``padding_distance``), ``sig_xy`` [B,L,2], ``sig_valid`` [B,Ts,L],
    queries ``q_xy`` [B,N,S,2] at steps ``q_step`` [S] long (clamped to the signal steps). Returns indices
    [B,N,S,k] into the key table ``[map tokens (M), signal tokens (Ts*L)]`` (signal j of step s at ``M + s L + j``)
    and the mask of real neighbours.
    """
    B, N, S, _ = q_xy.shape
    M = map_xy.shape[1]
    Ts, L = sig_valid.shape[1], sig_valid.shape[2]
    k = min(k, M + L)
    step = q_step.clamp(0, Ts - 1)
    idx_out, d_out = [], []
    chunk = max(1, int(2**24 // max(1, B * N * (M + L))))  # bound the distance matrix to ~16 M entries
    far = map_far[:, None, None, :]  # [B,1,1,M]
    for s0 in range(0, S, chunk):
        qs = q_xy[:, :, s0 : s0 + chunk].reshape(B, -1, 2)  # [B,N*c,2]
        dm = torch.cdist(qs, map_xy).reshape(B, N, -1, M) + far
        ds = torch.cdist(qs, sig_xy).reshape(B, N, -1, L)
        sv = sig_valid[:, step[s0 : s0 + chunk]]  # [B,c,L]
        ds = ds.masked_fill(~sv[:, None], float("inf"))
        dist, idx = torch.cat([dm, ds], dim=-1).topk(k, dim=-1, largest=False)
        sig = idx >= M
        idx = torch.where(sig, M + step[s0 : s0 + chunk][None, None, :, None] * L + (idx - M), idx)
        idx_out.append(idx)
        d_out.append(dist)
    return torch.cat(idx_out, dim=2), torch.isfinite(torch.cat(d_out, dim=2))


def nearest_agents(q_xy: torch.Tensor, q_valid: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest *other* valid agents at the same step, for queries ``q_xy`` [B,N,S,2] / ``q_valid``
    [B,N,S]: indices [B,N,S,k] into the agent-steps flattened as ``n S + s``, and the mask of real neighbours."""
    S, N = q_xy.shape[2], q_xy.shape[1]
    xy = q_xy.transpose(1, 2)  # [B,S,N,2]
    dist = torch.cdist(xy, xy)  # [B,S,N,N]
    eye = torch.eye(N, dtype=torch.bool, device=xy.device)
    bad = eye | ~q_valid.transpose(1, 2)[:, :, None, :]
    dist = dist.masked_fill(bad, float("inf"))
    dist, idx = dist.topk(k, dim=-1, largest=False)  # [B,S,N,k]
    idx, dist = idx.transpose(1, 2), dist.transpose(1, 2)  # [B,N,S,k]
    flat = idx * S + torch.arange(S, device=idx.device)[None, None, :, None]
    return flat, torch.isfinite(dist)


def candidate_count(k: int, num_map_tokens: int) -> int:
    """C: [choice] 3k (at least k + 16), so an agent keeps its list for several steps; never more than M."""
    return min(num_map_tokens, max(3 * k, k + 16))


def _full_distances(map_xy: torch.Tensor, map_far: torch.Tensor, q_xy: torch.Tensor) -> torch.Tensor:
    """[B, Q, M] distances from queries [B, Q, 2] to map tokens [B, M, 2] (+inf on padded tokens)."""
    d = torch.linalg.vector_norm(q_xy[:, :, None, :] - map_xy[:, None, :, :], dim=-1)
    return d + map_far[:, None, :]


def build_candidates(map_xy: torch.Tensor, map_far: torch.Tensor, q_xy: torch.Tensor, k: int) -> MapCandidates:
    """Candidate lists anchored at ``q_xy`` [B,N,2]; ``map_xy`` [B,M,2], ``map_far`` [B,M] (0 / +inf padding)."""
    return _candidates_from_distances(_full_distances(map_xy, map_far, q_xy), map_far, q_xy, k)


def _candidates_from_distances(d: torch.Tensor, map_far: torch.Tensor, q_xy: torch.Tensor, k: int) -> MapCandidates:
    M = d.shape[-1]
    C = candidate_count(k, M)
    dist, idx = d.topk(C, dim=-1, largest=False)  # sorted: dist[..., -1] is the farthest candidate
    n_real = torch.isfinite(map_far).sum(-1)  # [B] real map tokens per row
    complete = (n_real <= C)[:, None].expand_as(dist[..., 0])
    radius = torch.where(complete, torch.full_like(dist[..., -1], float("inf")), dist[..., -1])
    far = torch.where(torch.isfinite(dist), torch.zeros_like(dist), torch.full_like(dist, float("inf")))
    return MapCandidates(idx=idx, far=far, anchor=q_xy.detach().clone(), radius=radius)


def nearest_with_candidates(
    map_xy: torch.Tensor,
    map_far: torch.Tensor,
    sig_xy: torch.Tensor,
    sig_far: torch.Tensor,
    q_xy: torch.Tensor,
    sig_offset: int,
    k: int,
    cand: MapCandidates,
) -> tuple[torch.Tensor, torch.Tensor, MapCandidates]:
    """The ``k`` nearest of map tokens and signal tokens for queries ``q_xy`` [B,N,2] (one step).

    ``map_xy`` [B,M,2] / ``map_far`` [B,M]; ``sig_xy`` [B,L,2] / ``sig_far`` [B,L] (+inf where the signal token
    is not valid at this step). Returns indices [B,N,k] into the key table ``[map tokens (M), signal tokens]`` with
    signal token j at ``sig_offset + j``, the mask of real neighbours, and the candidate lists for the next step.
    """
    B, N, _ = q_xy.shape
    M, L = map_xy.shape[1], sig_xy.shape[1]
    C = cand.idx.shape[-1]
    k = min(k, M + L)
    # distances to the candidates (gathered per row: whole-row index_select, cheaper than advanced indexing)
    flat = cand.idx + torch.arange(B, device=q_xy.device)[:, None, None] * M
    cxy = map_xy.reshape(B * M, 2).index_select(0, flat.reshape(-1)).reshape(B, N, C, 2)
    dm = torch.linalg.vector_norm(cxy - q_xy[:, :, None, :], dim=-1) + cand.far
    ds = torch.linalg.vector_norm(sig_xy[:, None, :, :] - q_xy[:, :, None, :], dim=-1) + sig_far[:, None, :]
    # C >= min(M, k) (candidate_count), so the candidates and signals always hold k keys
    dist, pos = torch.cat([dm, ds], dim=-1).topk(k, dim=-1, largest=False)
    idx = torch.where(pos < C, cand.idx.gather(-1, pos.clamp(max=C - 1)), sig_offset + (pos - C))
    delta = torch.linalg.vector_norm(q_xy - cand.anchor, dim=-1)
    exact = (dist[..., -1] < cand.radius - delta) | torch.isinf(cand.radius)
    if bool(exact.all()):
        return idx, torch.isfinite(dist), cand
    # the bound failed for some agents: search those in full and re-anchor their candidate lists
    bi, ni = torch.nonzero(~exact, as_tuple=True)
    qf = q_xy[bi, ni][:, None, :]  # [F,1,2]
    d_full = _full_distances(map_xy[bi], map_far[bi], qf)[:, 0]  # [F,M]
    dist_f, idx_f = torch.cat([d_full, ds[bi, ni]], dim=-1).topk(k, dim=-1, largest=False)
    idx_f = torch.where(idx_f < M, idx_f, sig_offset + (idx_f - M))
    idx, dist = idx.clone(), dist.clone()
    idx[bi, ni] = idx_f
    dist[bi, ni] = dist_f
    fresh = _candidates_from_distances(d_full[:, None, :], map_far[bi], qf, k)
    new = MapCandidates(cand.idx.clone(), cand.far.clone(), cand.anchor.clone(), cand.radius.clone())
    new.idx[bi, ni] = fresh.idx[:, 0]
    new.far[bi, ni] = fresh.far[:, 0]
    new.anchor[bi, ni] = fresh.anchor[:, 0]
    new.radius[bi, ni] = fresh.radius[:, 0]
    return idx, torch.isfinite(dist), new
