"""Agent types, box sizes and the behaviour parameters that a continuous style (aggressiveness) induces.

The style is the latent ``b`` that NIVA tries to recover: one standard-normal scalar per agent that shifts every
behaviour parameter coherently (faster desired speed, shorter headway, harder acceleration, smaller gaps, shorter
gap acceptance), plus independent per-agent noise so that no parameter is a deterministic function of the style.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VEHICLE, PEDESTRIAN, CYCLIST = 1, 2, 3  # scenario_pb2.Track.ObjectType
TYPE_NAMES = {VEHICLE: "vehicle", PEDESTRIAN: "pedestrian", CYCLIST: "cyclist"}

# The discrete intention (latent z), shared by every agent type.
INTENTIONS = ("turn_left", "straight", "turn_right", "lane_change_left", "lane_change_right", "stop")
INTENTION_ID = {name: i for i, name in enumerate(INTENTIONS)}


@dataclass
class Behaviour:
    """Per-agent behaviour parameters (IDM and junction logic), all in SI units."""

    style: float
    desired_speed_factor: float  # x lane speed limit (vehicles); absolute m/s for pedestrians/cyclists below
    desired_speed: float  # m/s before the lane limit is applied (pedestrians/cyclists: absolute)
    time_headway: float  # s
    max_accel: float  # m/s^2
    comfort_brake: float  # m/s^2
    min_gap: float  # m
    lateral_wander: float  # m (amplitude of the slow lateral oscillation)
    gap_acceptance: float  # s (time gap needed before entering a conflicting movement)
    stop_dwell: float  # s at a stop sign
    lateral_accel: float  # m/s^2 comfortable in curves
    lane_change_time: float  # s


def _noisy(rng: np.random.Generator, base: float, style: float, gain: float, noise: float) -> float:
    return float(base * np.exp(gain * style + rng.normal(0.0, noise)))


def sample_behaviour(rng: np.random.Generator, agent_type: int, style: float) -> Behaviour:
    if agent_type == PEDESTRIAN:
        speed = float(np.clip(_noisy(rng, 1.3, style, 0.15, 0.05), 0.6, 2.2))
        factor = speed
    elif agent_type == CYCLIST:
        speed = float(np.clip(_noisy(rng, 5.0, style, 0.15, 0.05), 3.0, 8.0))
        factor = speed
    else:
        factor = float(np.clip(np.exp(0.22 * style + rng.normal(0.0, 0.02)), 0.6, 1.6))
        speed = factor
    beh = Behaviour(
        style=float(style),
        desired_speed_factor=factor,
        desired_speed=speed,
        time_headway=float(np.clip(_noisy(rng, 1.5, style, -0.25, 0.08), 0.8, 3.0)),
        max_accel=float(np.clip(_noisy(rng, 1.6, style, 0.25, 0.08), 0.8, 3.5)),
        comfort_brake=float(np.clip(_noisy(rng, 2.0, style, 0.20, 0.08), 1.2, 3.5)),
        min_gap=float(np.clip(_noisy(rng, 2.5, style, -0.20, 0.08), 1.5, 4.5)),
        lateral_wander=float(np.clip(_noisy(rng, 0.10, style, 0.25, 0.2), 0.02, 0.25)),
        gap_acceptance=float(np.clip(_noisy(rng, 5.0, style, -0.20, 0.08), 3.0, 8.0)),
        stop_dwell=float(np.clip(_noisy(rng, 1.2, style, -0.4, 0.15), 0.3, 3.0)),
        lateral_accel=float(np.clip(_noisy(rng, 2.0, style, 0.20, 0.08), 1.2, 3.5)),
        lane_change_time=float(np.clip(_noisy(rng, 4.5, style, -0.15, 0.08), 2.5, 7.0)),
    )
    if agent_type == PEDESTRIAN:  # walking scale: small gaps, gentle speed changes
        beh.time_headway *= 0.5
        beh.min_gap *= 0.25
        beh.max_accel *= 0.5
        beh.comfort_brake *= 0.75
    return beh


def sample_box(rng: np.random.Generator, agent_type: int) -> tuple[float, float, float]:
    """(length, width, height) in metres, per WOMD-like type distributions."""
    if agent_type == PEDESTRIAN:
        return float(rng.uniform(0.5, 0.9)), float(rng.uniform(0.5, 0.9)), float(rng.uniform(1.55, 1.9))
    if agent_type == CYCLIST:
        return float(rng.uniform(1.6, 1.95)), float(rng.uniform(0.6, 0.85)), float(rng.uniform(1.5, 1.85))
    if rng.random() < 0.06:  # vans, box trucks
        return float(rng.uniform(6.0, 8.5)), float(rng.uniform(2.1, 2.4)), float(rng.uniform(2.4, 3.2))
    length = float(np.clip(rng.normal(4.6, 0.4), 3.6, 5.8))
    width = float(np.clip(1.55 + 0.08 * length + rng.normal(0, 0.06), 1.65, 2.15))
    return length, width, float(np.clip(rng.normal(1.6, 0.15), 1.35, 2.1))
