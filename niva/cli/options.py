"""Option groups several commands share, and their translation into the job functions' keyword arguments.

Kept free of heavy imports (no PyTorch, no TensorFlow), so ``niva COMMAND --help`` stays fast.
"""

from __future__ import annotations

import argparse
import os

from niva.cli.argtypes import (
    bootstrap_count,
    correlation,
    float_between,
    non_negative,
    non_negative_float,
    positive,
)
from niva.executor import EXECUTORS, Executor, make_executor


# ------------------------------------------------------------------------------------------------ executor
def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """``--executor``, ``--scheduler``, ``--resources``, ``--scoring-resources`` (every job that submits work)."""
    parser.add_argument("--executor", choices=EXECUTORS, default="local",
                        help="where the work runs: local (this machine's process pools, --workers; default) or dask "
                             "(a Dask cluster, --scheduler)")
    parser.add_argument("--scheduler", default=None,
                        help="with --executor dask: tcp://HOST:PORT of a running `dask scheduler`, or local:N for a "
                             "LocalCluster of N worker processes on 127.0.0.1")
    parser.add_argument("--resources", default=None,
                        help="with --executor dask: Dask worker resources each rollout task needs, e.g. GPU=1 (runs "
                             "rollouts only on workers started with `--resources GPU=1`)")
    parser.add_argument("--scoring-resources", default=None,
                        help="with --executor dask: resources each scoring task needs, e.g. CPU=1 (keeps scoring on "
                             "workers started with `--resources CPU=1`); default: any worker")


def executor_from_args(args: argparse.Namespace) -> Executor:
    return make_executor(getattr(args, "executor", "local"), getattr(args, "scheduler", None),
                         getattr(args, "resources", None), getattr(args, "scoring_resources", None))


# ------------------------------------------------------------------------------------------------ policies
def add_policy_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every job that builds a policy shares (rollout, submit-test, eval-val)."""
    parser.add_argument("--policy", required=False, default=None, help="policy name (`niva rollout --list-policies`)")
    parser.add_argument("--checkpoint", default=None, help="model checkpoint, for learned policies (e.g. niva)")
    parser.add_argument("--rollouts", type=positive, default=32, help="rollouts per scenario (submissions need 32)")
    parser.add_argument("--seed", type=int, default=0, help="run seed (per-scenario seeds derive from it)")
    parser.add_argument("--workers", type=positive, default=1, help="processes, splitting the work by shard")
    parser.add_argument("--max-scenarios", type=positive, default=None, help="only the first N scenarios")
    parser.add_argument("--batch-size", type=positive, default=8, help="scenarios per policy call")
    parser.add_argument("--skip-corrupt", action="store_true",
                        help="skip corrupt records / invalid scenarios instead of failing")


# The NivaPolicy keyword arguments the NIVA options set (their dest names).
_NIVA_OPTIONS = ("n_map", "n_agent", "device", "noise", "noise_scale", "constraints", "safety_gap", "gap_brake",
                 "noise_rho", "road_guard_pivot", "gap_heading", "centre_line_guard", "lane_keep",
                 "lane_keep_dead_zone", "red_light_brake",
                 "road_guard", "rest_speed", "intention", "aggressiveness", "style_direction")


def add_niva_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of the NIVA policy (``niva rollout --policy niva ...``)."""
    g = parser.add_argument_group("NIVA policy (only with --policy niva)")
    g.add_argument("--n-map", type=non_negative, default=None,
                   help="map neighbours per agent-step (default: the checkpoint's)")
    g.add_argument("--n-agent", type=non_negative, default=None,
                   help="agent neighbours per agent-step (default: the checkpoint's)")
    g.add_argument("--device", default=None, help="cpu | cuda | auto (default cpu)")
    g.add_argument("--noise", choices=("fixed", "fresh"), default=None,
                   help="one noise vector per agent and rollout (fixed, the paper) or a fresh one every step "
                        "(default: the checkpoint's sample_noise)")
    g.add_argument("--noise-rho", type=correlation, default=None, metavar="RHO",
                   help="fresh noise: correlate the steps' noise, AR(1) with lag-one correlation RHO in [0, 1) "
                        "(0 = independent; default: the checkpoint's sample_noise_rho)")
    g.add_argument("--noise-scale", type=float, default=None, metavar="T",
                   help="sampling temperature: the noise is multiplied by T (default: the checkpoint's)")
    g.add_argument("--constraints", choices=("true", "false"), default=None,
                   help="displacement-space checkpoints: project vehicle/cyclist steps onto the kinematic motion "
                        "constraints (default: the checkpoint's sample_constraints)")
    g.add_argument("--safety-gap", type=float, default=None, metavar="M",
                   help="kinematic-space checkpoints: cap vehicle steps to keep M metres to the leader (0 = off; "
                        "default: the checkpoint's sample_safety_gap)")
    g.add_argument("--gap-brake", type=non_negative_float, default=None, metavar="B",
                   help="with the safety gap: brake for the leader in time, at B m/s^2 (Gipps' safe speed; 0 = stop "
                        "at the gap in one step; default: the checkpoint's sample_gap_brake)")
    g.add_argument("--gap-heading", type=float_between(0.0, 180.0, "degrees"), default=None, metavar="DEG",
                   help="with the safety gap: only agents heading within DEG degrees of the follower's heading are "
                        "its leader (180 = any agent in the corridor ahead; default: the checkpoint's "
                        "sample_gap_heading)")
    g.add_argument("--road-guard", choices=("true", "false"), default=None,
                   help="vehicle/cyclist steps never take the box further off the road (niva.sim.road_guard; "
                        "default: the checkpoint's sample_road_guard)")
    g.add_argument("--road-guard-pivot", type=float_between(0.0, 0.5, "of the box length"), default=None, metavar="F",
                   help="with the road guard: let its alternatives hold the heading and turn the box about a point F "
                        "x its length behind the centre (0.3: a car's rear axle; 0 = the centre only; default: the "
                        "checkpoint's sample_road_guard_pivot)")
    g.add_argument("--centre-line-guard", choices=("true", "false"), default=None,
                   help="vehicle/cyclist steps never take the box further across a solid yellow centre line "
                        "(niva.sim.road_guard; default: the checkpoint's sample_centre_line_guard)")
    g.add_argument("--lane-keep", type=float_between(0.0, 1.0, "per step"), default=None, metavar="W",
                   help="vehicles off their lane's centre are steered back, the sampled heading change blended "
                        "towards a pure-pursuit one with weight up to W per step (niva.sim.lane_keep; 0 = off; "
                        "default: the checkpoint's sample_lane_keep)")
    g.add_argument("--lane-keep-dead-zone", type=non_negative_float, default=None, metavar="M",
                   help="with --lane-keep: the rule starts M metres off the lane centre, full at 2M (default: the "
                        "checkpoint's sample_lane_keep_dead_zone)")
    g.add_argument("--red-light-brake", type=non_negative_float, default=None, metavar="B",
                   help="vehicles/cyclists that can still stop at a red stop line ahead (braking at up to 2B) stop "
                        "at it, braking at B m/s^2 in time (0 = off; default: the checkpoint's "
                        "sample_red_light_brake)")
    g.add_argument("--rest-speed", type=non_negative_float, default=None, metavar="V",
                   help="a pedestrian whose expected step is slower than V m/s stands still (0 = off; default: the "
                        "checkpoint's sample_rest_speed)")
    g.add_argument("--intention", default=None, metavar="K|ID=K,...",
                   help="fix the intention index for every agent (K) or per object id (ID=K,...)")
    g.add_argument("--aggressiveness", default=None, metavar="S|ID=S,...",
                   help="fix the style to S prior std along the checkpoint's aggressiveness direction "
                        "(fitted on the training split on first use; see README 'Sampling and control')")
    g.add_argument("--style-direction", default=None, metavar="JSON",
                   help="aggressiveness direction file (default: beside the checkpoint)")


def policy_kwargs(args: argparse.Namespace) -> dict:
    """The policy's keyword arguments: ``--checkpoint`` if given, and, for ``--policy niva``, the NIVA options the
    user set (the others are left to the policy's defaults)."""
    base = {"checkpoint": args.checkpoint} if getattr(args, "checkpoint", None) else {}
    if getattr(args, "policy", None) != "niva":
        return base
    return {**base, **{k: getattr(args, k) for k in _NIVA_OPTIONS if getattr(args, k, None) is not None}}


# ------------------------------------------------------------------------------------------------ scoring
def add_scoring_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by ``niva evaluate`` and ``niva eval-val``."""
    parser.add_argument("--config", default="2024", help="metric config: 2024, 2025 or a textproto path (default 2024)")
    parser.add_argument("--workers", type=positive, default=max(1, (os.cpu_count() or 1)),
                        help="official-engine worker processes (default: CPU count)")
    parser.add_argument("--engine", choices=("official", "fast", "both"), default=None,
                        help="official (the reference; default), fast (niva.wosac.fast) or both (parity evidence)")
    parser.add_argument("--official-sample", type=float, default=None,
                        help="engine both: re-score only this fraction (>= 2 scenarios) with the official engine")
    parser.add_argument("--bootstrap", type=bootstrap_count, default=1000, help="bootstrap resamples for the 95%% CIs")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap / sampling seed")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_executor_arguments(parser)


def comma_list(value: str) -> list[str]:
    """``a,b,,c`` -> ``["a", "b", "c"]`` (``--data`` lists of shards, ``--policies``)."""
    return [v for v in value.split(",") if v]
