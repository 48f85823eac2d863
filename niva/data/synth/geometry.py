"""Planar polyline helpers for building road geometry (numpy only, local frame, metres).

Every map polyline is built here at a fixed spacing, because the official metric's cost grows with the number of
road-edge and lane points, and the red-light feature's nearest-lane search is only faithful for short segments.
"""

from __future__ import annotations

import numpy as np

LANE_SPACING = 0.5  # lane centres, as in WOMD
EDGE_SPACING = 1.0  # road edges / lines: coarser, since the official distance-to-road-edge is O(points)


def cumulative_length(xy: np.ndarray) -> np.ndarray:
    """Arc length at each vertex (first is 0)."""
    if len(xy) < 2:
        return np.zeros(len(xy))
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def dedupe(xy: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Drop consecutive duplicate vertices (degenerate segments break the official signed distance)."""
    if len(xy) < 2:
        return xy
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > eps])
    return xy[keep]


def resample(xy: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a polyline at (nearly) uniform arc-length spacing, keeping both end points."""
    xy = dedupe(np.asarray(xy, dtype=np.float64))
    s = cumulative_length(xy)
    total = s[-1]
    if total <= 0:
        return xy[:1].copy()
    n = max(1, int(np.ceil(total / spacing - 1e-9)))
    t = np.linspace(0.0, total, n + 1)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=1)


def adaptive_resample(xy: np.ndarray, straight_spacing: float = 2.0, curve_spacing: float = 1.0,
                      curvature_threshold: float = 1 / 150) -> np.ndarray:
    """Vertices every ``curve_spacing`` m where the line bends and every ``straight_spacing`` m where it is straight.

    Road edges are queried by the official metric against every agent corner at every step, so their point count
    is the metric's main cost; straight runs lose nothing with fewer vertices (the signed distance is exact there).
    """
    fine = resample(xy, 0.25)
    if len(fine) < 3:
        return fine
    k = curvature(fine)
    k = np.convolve(k, np.ones(9) / 9, mode="same")
    s = cumulative_length(fine)
    keep = [0]
    for i in range(1, len(fine) - 1):
        step = curve_spacing if k[i] > curvature_threshold else straight_spacing
        if s[i] - s[keep[-1]] >= step - 1e-9:
            keep.append(i)
    if s[-1] - s[keep[-1]] < 0.3 and len(keep) > 1:
        keep.pop()
    keep.append(len(fine) - 1)
    return fine[keep]


def headings(xy: np.ndarray) -> np.ndarray:
    """Tangent direction at each vertex (central differences; ends one-sided)."""
    if len(xy) < 2:
        return np.zeros(len(xy))
    d = np.gradient(xy, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def offset(xy: np.ndarray, distance: float | np.ndarray) -> np.ndarray:
    """Offset a polyline sideways; positive = to the left of the direction of travel."""
    h = headings(xy)
    normal = np.stack([-np.sin(h), np.cos(h)], axis=1)
    return xy + normal * np.asarray(distance, dtype=np.float64).reshape(-1, 1)


def curvature(xy: np.ndarray) -> np.ndarray:
    """Unsigned curvature at each vertex (1/m), from the heading change per arc length."""
    if len(xy) < 3:
        return np.zeros(len(xy))
    h = np.unwrap(headings(xy))
    s = cumulative_length(xy)
    k = np.abs(np.gradient(h, s, edge_order=1))
    return np.nan_to_num(k)


def hermite(p0, h0: float, p1, h1: float, spacing: float = LANE_SPACING, tangent_scale: float = 1.0) -> np.ndarray:
    """A cubic Hermite curve from pose (p0, h0) to pose (p1, h1), resampled at ``spacing``.

    Connectors inside junctions are drawn this way: tangent-continuous with the lanes they join, so heading and
    yaw rate stay smooth for agents that follow them.
    """
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    chord = np.linalg.norm(p1 - p0)
    m = chord * tangent_scale
    t0 = np.array([np.cos(h0), np.sin(h0)]) * m
    t1 = np.array([np.cos(h1), np.sin(h1)]) * m
    u = np.linspace(0.0, 1.0, max(8, int(chord / spacing) * 4))[:, None]
    h00 = 2 * u**3 - 3 * u**2 + 1
    h10 = u**3 - 2 * u**2 + u
    h01 = -2 * u**3 + 3 * u**2
    h11 = u**3 - u**2
    pts = h00 * p0 + h10 * t0 + h01 * p1 + h11 * t1
    return resample(pts, spacing)


def line(p0, p1, spacing: float) -> np.ndarray:
    """A straight segment resampled at ``spacing``."""
    return resample(np.stack([np.asarray(p0, float), np.asarray(p1, float)]), spacing)


def rotation(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def rectangle(center, heading: float, length: float, width: float) -> np.ndarray:
    """Four corners (counter-clockwise) of an oriented rectangle: crosswalk, speed bump and driveway polygons."""
    c = np.asarray(center, dtype=np.float64)
    u = np.array([np.cos(heading), np.sin(heading)])
    v = np.array([-u[1], u[0]])
    hl, hw = length / 2, width / 2
    return np.stack([c - u * hl - v * hw, c + u * hl - v * hw, c + u * hl + v * hw, c - u * hl + v * hw])


def wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
