"""Features -> per-scenario WOSAC metrics, as ``metrics.compute_scenario_metrics_for_features_bundle``.

Returns exactly the official per-scenario dict: the ``SimAgentMetrics`` field names (values rounded to float32,
as the proto stores them) plus ``scenario_id``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from niva.data.scenario import CURRENT_TIME_INDEX
from niva.devices import resolve_device
from niva.grouping import group_by_budget
from niva.wosac.aggregate import METRIC_FIELDS
from niva.wosac.fast import estimators as est
from niva.wosac.fast.batch import Batch, collate
from niva.wosac.fast.interaction import distance_to_nearest_object, time_to_collision
from niva.wosac.fast.kinematics import (
    DT,
    central_diff,
    displacement_error,
    kinematic_features,
    kinematic_validity,
)
from niva.wosac.fast.map_features import distance_to_road_edge, red_light_violation
from niva.wosac.fast.prepare import FastInputError, PreparedScenario, prepare

LIKELIHOOD_FIELDS = (
    "linear_speed", "linear_acceleration", "angular_speed", "angular_acceleration",
    "distance_to_nearest_object", "collision_indication", "time_to_collision",
    "distance_to_road_edge", "offroad_indication", "traffic_light_violation",
)
assert tuple(f + "_likelihood" for f in LIKELIHOOD_FIELDS) == METRIC_FIELDS[3:13], "SimAgentMetrics changed"
TYPE_VEHICLE = 1
F = CURRENT_TIME_INDEX + 1  # first future step


@dataclass
class Features:
    """Per sample (0 = log, 1.. = rollouts), evaluated object and future step: [S, A, E, 80] unless noted."""

    valid: torch.Tensor
    linear_speed: torch.Tensor
    linear_acceleration: torch.Tensor
    angular_speed: torch.Tensor
    angular_acceleration: torch.Tensor
    distance_to_nearest_object: torch.Tensor
    time_to_collision: torch.Tensor
    distance_to_road_edge: torch.Tensor
    traffic_light_violation: torch.Tensor
    ade: torch.Tensor  # [S, A, E]


def compute_features(batch: Batch) -> Features:
    s, a, n, t_all, _ = batch.xyzh.shape
    e = batch.n_eval
    x, y, z, h = batch.xyzh.unbind(-1)  # [S, A, N, 91]
    lwh = batch.lwh[:, None].expand(s, a, n, t_all, 3)
    length, width, height = lwh.unbind(-1)
    valid = batch.valid

    speed, accel, ang_speed, ang_accel = kinematic_features(x[:, :, :e], y[:, :, :e], z[:, :, :e], h[:, :, :e])

    flat = lambda v: v[..., F:].reshape(s * a, n, -1)  # noqa: E731
    rows = batch.eval_mask[:, None].expand(s, a, e).reshape(s * a, e)
    dist_obj = distance_to_nearest_object(flat(x), flat(y), flat(length), flat(width), flat(h), flat(valid), e,
                                          row_mask=rows)
    speed2d = torch.linalg.vector_norm(central_diff(torch.stack([x, y, torch.zeros_like(x)], dim=0)), dim=0) / DT
    ttc = time_to_collision(flat(x), flat(y), flat(length), flat(width), flat(h), flat(valid), e, flat(speed2d))

    fut_valid = valid[:, :, :e, F:]
    # Padding slots of the evaluated axis (scenarios with fewer evaluated agents) are never scored: skip them.
    scored = fut_valid & batch.eval_mask[:, None, :, None]
    if batch.road_edges is not None:
        road = distance_to_road_edge(batch, batch.xyzh[:, :, :e, F:], batch.lwh[:, :e, F:], scored)
    else:
        road = torch.full_like(fut_valid, float("nan"), dtype=x.dtype)
    red = red_light_violation(batch, torch.stack([x, y], dim=-1)[:, :, :e, CURRENT_TIME_INDEX:], scored)

    log_valid = valid[:, 0, :e]  # [S, E, 91]
    err = displacement_error(batch.xyzh[:, :, :e, :, :3], batch.xyzh[:, :1, :e, :, :3])
    ade = torch.where(log_valid[:, None], err, torch.zeros_like(err)).sum(-1) / log_valid.sum(-1).float()[:, None]

    shape = (s, a, e, -1)
    return Features(
        valid=fut_valid,
        linear_speed=speed[..., F:], linear_acceleration=accel[..., F:],
        angular_speed=ang_speed[..., F:], angular_acceleration=ang_accel[..., F:],
        distance_to_nearest_object=dist_obj.reshape(shape), time_to_collision=ttc.reshape(shape),
        distance_to_road_edge=road, traffic_light_violation=red, ade=ade,
    )


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per scenario mean over the masked entries (0/0 -> NaN, as ``_reduce_average_with_validity``)."""
    v = torch.where(mask, values.double(), torch.zeros_like(values, dtype=torch.float64))
    return v.flatten(1).sum(1) / mask.flatten(1).sum(1).double()


def metrics_from_features(config, batch: Batch, f: Features) -> list[dict]:
    emask = batch.eval_mask  # [S, E]
    log_valid = f.valid[:, 0] & emask[..., None]  # [S, E, T]
    speed_valid, accel_valid = kinematic_validity(log_valid)
    is_vehicle = (batch.eval_type == TYPE_VEHICLE) & emask

    def series(name: str, values: torch.Tensor) -> torch.Tensor:
        return est.log_likelihood_timeseries(getattr(config, name), values[:, 0], values[:, 1:], emask)

    def scenario_level(name: str, log_flag: torch.Tensor, sim_flag: torch.Tensor) -> torch.Tensor:
        ll = est.log_likelihood_scenario_level(getattr(config, name), log_flag, sim_flag, emask)
        return torch.exp(_masked_mean(ll, emask))

    lik = {}
    lik["linear_speed"] = torch.exp(_masked_mean(series("linear_speed", f.linear_speed), speed_valid))
    lik["angular_speed"] = torch.exp(_masked_mean(series("angular_speed", f.angular_speed), speed_valid))
    lik["linear_acceleration"] = torch.exp(_masked_mean(series("linear_acceleration", f.linear_acceleration),
                                                        accel_valid))
    lik["angular_acceleration"] = torch.exp(_masked_mean(series("angular_acceleration", f.angular_acceleration),
                                                         accel_valid))
    lv = log_valid[:, None]  # [S, 1, E, T]
    collision = (f.distance_to_nearest_object < 0.0) & lv
    col_any = collision.any(-1)  # [S, A, E]
    lik["collision_indication"] = scenario_level("collision_indication", col_any[:, 0], col_any[:, 1:])
    lik["distance_to_nearest_object"] = torch.exp(
        _masked_mean(series("distance_to_nearest_object", f.distance_to_nearest_object), log_valid))
    lik["time_to_collision"] = torch.exp(
        _masked_mean(series("time_to_collision", f.time_to_collision), log_valid & is_vehicle[..., None]))
    offroad = (f.distance_to_road_edge > 0.0) & lv
    off_any = offroad.any(-1)
    lik["offroad_indication"] = scenario_level("offroad_indication", off_any[:, 0], off_any[:, 1:])
    lik["distance_to_road_edge"] = torch.exp(
        _masked_mean(series("distance_to_road_edge", f.distance_to_road_edge), log_valid))
    tl_valid = (log_valid & is_vehicle[..., None])[:, None]
    tl_any = (f.traffic_light_violation & tl_valid).any(-1)
    lik["traffic_light_violation"] = scenario_level("traffic_light_violation", tl_any[:, 0], tl_any[:, 1:])

    n_obj = emask.sum(1).double()  # [S]
    r = f.ade.shape[1] - 1
    sim_ade = torch.where(emask[:, None], f.ade[:, 1:].double(), torch.zeros_like(f.ade[:, 1:], dtype=torch.float64))
    per_rollout = sim_ade.sum(-1) / n_obj[:, None]  # [S, R]
    ade = per_rollout.mean(1)
    min_ade = per_rollout.amin(1)
    rate = lambda flags: (flags[:, 1:] & emask[:, None]).sum((1, 2)).double() / (r * n_obj)  # noqa: E731
    tl_rate_flags = (f.traffic_light_violation & lv).any(-1)

    weights = {name: float(getattr(config, name).metametric_weight) for name in LIKELIHOOD_FIELDS}
    lik_np = {name: v.cpu().numpy().astype(np.float32) for name, v in lik.items()}
    rows = []
    cols = {
        "average_displacement_error": ade, "min_average_displacement_error": min_ade,
        "simulated_collision_rate": rate(col_any), "simulated_offroad_rate": rate(off_any),
        "simulated_traffic_light_violation_rate": rate(tl_rate_flags),
    }
    cols_np = {k: v.cpu().numpy() for k, v in cols.items()}
    for i, sid in enumerate(batch.scenario_ids):
        row: dict = {"scenario_id": sid}
        meta = 0.0
        for name in LIKELIHOOD_FIELDS:
            meta += weights[name] * float(lik_np[name][i])
        row["metametric"] = float(np.float32(meta))
        for k in ("average_displacement_error", "min_average_displacement_error"):
            row[k] = float(np.float32(cols_np[k][i]))
        for name in LIKELIHOOD_FIELDS:
            row[name + "_likelihood"] = float(lik_np[name][i])
        for k in ("simulated_collision_rate", "simulated_offroad_rate", "simulated_traffic_light_violation_rate"):
            row[k] = float(np.float32(cols_np[k][i]))
        rows.append(row)
    return rows


def _resolve_config(config):
    if isinstance(config, (str, bytes)) or hasattr(config, "__fspath__"):
        from niva.wosac.config import load_metrics_config

        return load_metrics_config(config)
    return config


def check_scorable(item: PreparedScenario) -> None:
    if item.road_edges is None:
        # The official compute_distance_to_road_edge raises ValueError('Missing road edges.') here.
        raise FastInputError(f"scenario {item.scenario_id}: no road edges (the official metric cannot score it)")


def _batches(items: list[PreparedScenario], pair_budget: int) -> list[list[int]]:
    """Index groups with one rollout count each and about ``pair_budget`` (sample, eval, object, step) pairs."""
    out: list[list[int]] = []
    by_r: dict[int, list[int]] = {}
    for i, it in enumerate(items):
        by_r.setdefault(it.n_rollouts, []).append(i)
    for idx in by_r.values():
        # Similar sizes share a batch, so little is spent on padding objects (rows are returned in input order).
        idx = sorted(idx, key=lambda i: (items[i].n_eval, items[i].xyzh.shape[1]))
        costs = (items[i].xyzh.shape[0] * items[i].n_eval * items[i].xyzh.shape[1] * 80 for i in idx)
        out.extend([idx[p] for p in group] for group in group_by_budget(costs, pair_budget))
    return out


def score_prepared(items: list[PreparedScenario], config, device=None, pair_budget: int = 6_000_000,
                   threads: int | None = 1) -> list[dict]:
    """Score already prepared scenarios (see ``score_scenarios``); raises ``FastInputError`` for unscorable ones."""
    config = _resolve_config(config)
    device = resolve_device(device)
    for it in items:
        check_scorable(it)
    rows: list[dict | None] = [None] * len(items)
    saved_threads = torch.get_num_threads()
    if device.type == "cpu" and threads:
        # The engine works on many small chunks; intra-op threads mostly spin there (and starve other processes
        # on a shared box: measured 4x slower wall time with 2 threads than with 1 on a loaded 2-core machine).
        # Scale with processes instead.
        torch.set_num_threads(threads)
    try:
        with torch.no_grad():
            for group in _batches(items, pair_budget):
                batch = collate([items[i] for i in group], device)
                for i, row in zip(group, metrics_from_features(config, batch, compute_features(batch))):
                    rows[i] = row
    finally:
        torch.set_num_threads(saved_threads)
    return rows  # type: ignore[return-value]


def score_scenarios(scenarios, rollouts, config="2024", device=None, pair_budget: int = 6_000_000,
                    on_error: Callable[[str, Exception], None] | None = None, threads: int | None = 1) -> list[dict]:
    """Score each (Scenario proto, ScenarioRollouts) pair; one official-format dict per scenario, in input order.

    ``config``: a ``SimAgentMetricsConfig`` or a name/path for ``niva.wosac.config.load_metrics_config``.
    ``device``: torch device (default CUDA when available). Scenarios are padded into batches of about
    ``pair_budget`` box pairs (memory scales with it). ``on_error``: None raises ``FastInputError`` for the first
    unscorable scenario (as the official engine would for that scenario); a callable gets
    ``(scenario_id, exception)`` and that scenario is left out of the returned rows. ``threads``: torch intra-op
    threads on CPU while scoring (default 1, see ``score_prepared``; None leaves torch's setting alone).
    """
    scenarios, rollouts = list(scenarios), list(rollouts)
    if len(scenarios) != len(rollouts):
        raise ValueError(f"score_scenarios: {len(scenarios)} scenarios but {len(rollouts)} rollouts")
    items = []
    for sc, ro in zip(scenarios, rollouts):
        try:
            sid = getattr(ro, "scenario_id", sc.scenario_id)
            if sid and sid != sc.scenario_id:
                raise FastInputError(f"rollouts for scenario {sid!r} paired with scenario {sc.scenario_id!r}")
            item = prepare(sc, ro)
            check_scorable(item)
            items.append(item)
        except FastInputError as exc:
            if on_error is None:
                raise
            on_error(sc.scenario_id, exc)
    return score_prepared(items, config, device, pair_budget, threads)
