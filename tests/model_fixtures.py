"""Tiny NIVA configs and batches for the model tests (built from the hand-made protos in ``scenario_builder``)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from scenario_builder import full_scenario, minimal_scenario

from niva.data.features import collate, scene_features
from niva.data.scenario import ScenarioArrays, scenario_from_proto
from niva.model.config import NivaConfig

torch.set_num_threads(1)  # the box is shared: more intra-op threads oversubscribe the 2 cores (many times slower)


def tiny_config(**changes) -> NivaConfig:
    return NivaConfig.profile("tiny").replace(**changes)


def scenes() -> list[ScenarioArrays]:
    """Two small scenarios: the full one (every map type, signals, late/vanishing agents) and a two-lane one."""
    return [scenario_from_proto(full_scenario()),
            scenario_from_proto(minimal_scenario("b0000000000000001", num_tracks=3))]


def batch_of(arrays, cfg):
    return collate([scene_features(a, cfg) for a in arrays])


def transform_scene(arr: ScenarioArrays, angle: float, shift=(0.0, 0.0)) -> ScenarioArrays:
    """The same scenario rotated by ``angle`` about the origin and translated by ``shift`` (tracks, velocities,
    map points, stop points)."""
    c, s = math.cos(angle), math.sin(angle)

    def rot(x, y):
        x = x.astype(np.float64)
        y = y.astype(np.float64)
        return (c * x - s * y + shift[0]).astype(np.float32), (s * x + c * y + shift[1]).astype(np.float32)

    tr = arr.tracks
    x, y = rot(tr.x, tr.y)
    vx = (c * tr.vx - s * tr.vy).astype(np.float32)
    vy = (s * tr.vx + c * tr.vy).astype(np.float32)
    heading = np.arctan2(np.sin(tr.heading + angle), np.cos(tr.heading + angle)).astype(np.float32)
    tracks = dataclasses.replace(tr, x=x, y=y, vx=vx, vy=vy, heading=heading)
    pts = arr.map.points.copy()
    pts[:, 0], pts[:, 1] = rot(arr.map.points[:, 0], arr.map.points[:, 1])
    sp = arr.signals.stop_point.copy()
    sp[:, 0], sp[:, 1] = rot(arr.signals.stop_point[:, 0], arr.signals.stop_point[:, 1])
    return arr.replace(tracks=tracks, map=dataclasses.replace(arr.map, points=pts),
                       signals=dataclasses.replace(arr.signals, stop_point=sp))


def latents(model, batch, seed: int = 0):
    """Fixed intentions [B,N] and styles [B,N,Sb] for a batch."""
    g = torch.Generator().manual_seed(seed)
    B, N = batch.agent_type.shape
    z = torch.randint(0, model.cfg.num_intentions, (B, N), generator=g)
    b = torch.randn(B, N, model.cfg.style_dim, generator=g)
    return z, b


def randomise_gates(model, seed: int = 0) -> None:
    """Give the zero-initialised adaLN gates and variance head random values, so tests exercise the whole
    closed-loop path (at init it is the identity by design)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for blk in model.blocks:
            w = blk.modulation[1].weight
            w.copy_(torch.randn(w.shape, generator=g) * 0.5)
            blk.modulation[1].bias.copy_(torch.randn(w.shape[0], generator=g) * 0.5 + 1.0)
        model.head_dlogvar.weight.copy_(torch.randn(model.head_dlogvar.weight.shape, generator=g) * 0.05)
        model.action_skip.weight.copy_(torch.randn(model.action_skip.weight.shape, generator=g) * 0.5)
