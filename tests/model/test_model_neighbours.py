"""The cached sampler's fast paths compute exactly what the model's definitions say (up to float round-off)."""

from __future__ import annotations

import math

import torch

from niva.model.config import NivaConfig
from niva.model.neighbours import build_candidates, candidate_count, nearest_map_tokens, nearest_with_candidates
from niva.model.niva import RelativeAttention, RelativeEncoding, relative_geometry


def _brute_force(map_xy, map_far, sig_xy, sig_far, q_xy, sig_offset, k):
    d = torch.cat([torch.cdist(q_xy, map_xy) + map_far[:, None], torch.cdist(q_xy, sig_xy) + sig_far[:, None]], -1)
    dist, idx = d.topk(k, dim=-1, largest=False)
    M = map_xy.shape[1]
    return torch.where(idx < M, idx, sig_offset + idx - M), torch.isfinite(dist)


def test_candidate_search_equals_full_search_while_agents_move():
    g = torch.Generator().manual_seed(0)
    B, N, M, L, k = 3, 7, 120, 5, 8
    map_xy = torch.rand(B, M, 2, generator=g) * 200
    map_far = torch.zeros(B, M)
    map_far[1, 90:] = float("inf")  # padded map tokens in one row
    sig_xy = torch.rand(B, L, 2, generator=g) * 200
    q = torch.rand(B, N, 2, generator=g) * 200
    cand = build_candidates(map_xy, map_far, q, k)
    assert cand.idx.shape[-1] == candidate_count(k, M)
    re_anchored = 0
    for step in range(60):
        q = q + torch.randn(B, N, 2, generator=g) * 2.5  # up to several metres per step, some agents jump
        sig_far = torch.where(torch.rand(B, L, generator=g) < 0.5, 0.0, float("inf"))  # signals come and go
        offset = M + step * L
        idx, mask, new = nearest_with_candidates(map_xy, map_far, sig_xy, sig_far, q, offset, k, cand)
        ref_idx, ref_mask = _brute_force(map_xy, map_far, sig_xy, sig_far, q, offset, k)
        assert torch.equal(mask, ref_mask)
        assert torch.equal(idx.sort(-1).values, ref_idx.sort(-1).values), f"step {step}: neighbour sets differ"
        sig_valid = torch.isfinite(sig_far)[:, None].expand(B, step + 1, L)  # the full search, at this step
        full_idx, full_mask = nearest_map_tokens(map_xy, map_far, sig_xy, sig_valid, q[:, :, None],
                                                 torch.tensor([step]), k)
        assert torch.equal(full_mask[:, :, 0], ref_mask)
        assert torch.equal(full_idx[:, :, 0].sort(-1).values, ref_idx.sort(-1).values)
        re_anchored += int((new.anchor != cand.anchor).any(-1).sum())
        cand = new
    assert re_anchored > 0  # the bound did fail sometimes, and the full search of those agents was exercised


def test_candidates_cover_small_maps_without_ever_re_searching():
    map_xy = torch.rand(1, 10, 2) * 50
    q = torch.rand(1, 4, 2) * 50
    cand = build_candidates(map_xy, torch.zeros(1, 10), q, 16)  # fewer map tokens than k
    assert torch.isinf(cand.radius).all()
    idx, mask, new = nearest_with_candidates(map_xy, torch.zeros(1, 10), torch.zeros(1, 0, 2), torch.zeros(1, 0),
                                             q + 100.0, 10, 16, cand)
    assert new is cand and mask.sum(-1).eq(10).all()


def test_relative_encoding_same_time_shortcut_equals_dt_zero():
    cfg = NivaConfig.profile("tiny")
    enc = RelativeEncoding(cfg)
    torch.nn.init.normal_(enc.mlp.fc1.bias)
    q_pose, k_pose = torch.randn(5, 3) * 10, torch.randn(5, 6, 3) * 10
    t = torch.full((5,), 0.7)
    with torch.no_grad():
        full = enc(relative_geometry(q_pose, t, k_pose, t[:, None].expand(5, 6)))
        short = enc(relative_geometry(q_pose, t, k_pose, None))
    assert short.shape == full.shape
    torch.testing.assert_close(short, full, atol=1e-5, rtol=1e-5)


def test_relative_attention_equals_projected_key_formula():
    torch.manual_seed(0)
    D, h, P, k = 16, 2, 9, 5
    att = RelativeAttention(D, h, 0.0).eval()
    q, x, rel = torch.randn(P, D), torch.randn(P, k, D), torch.randn(P, k, D)
    mask = torch.rand(P, k) > 0.3
    mask[0] = False  # a row without keys outputs the output bias only (zero attention)
    with torch.no_grad():
        kv = att.kv(x + rel)  # the spec's form: project every key + relative encoding
        kk, vv = kv.reshape(P, k, 2, h, D // h).unbind(2)
        qq = att.q(q).reshape(P, 1, h, D // h)
        s = (qq * kk).sum(-1) / math.sqrt(D // h)
        a = torch.softmax(s.masked_fill(~mask[..., None], -1e30), dim=1) * mask[..., None]
        ref = att.out((a[..., None] * vv).sum(1).reshape(P, D))
        out = att(q, x, rel, mask)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out[0], att.out.bias.detach())
