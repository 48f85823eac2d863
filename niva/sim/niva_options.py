"""Command-line options of the NIVA policy (``niva rollout --policy niva ...``), kept free of heavy imports so
``niva rollout --help`` stays fast. ``niva_policy_kwargs(args)`` turns them into ``NivaPolicy`` keyword arguments."""

from __future__ import annotations

import argparse

from niva.argtypes import non_negative

_OPTIONS = ("n_map", "n_agent", "device", "noise", "noise_scale", "constraints", "safety_gap", "road_guard",
            "intention",
            "aggressiveness", "style_direction")


def add_niva_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("NIVA policy (only with --policy niva)")
    g.add_argument("--n-map", type=non_negative, default=None, help="map neighbours per agent-step (default: the checkpoint's)")
    g.add_argument("--n-agent", type=non_negative, default=None, help="agent neighbours per agent-step (default: the checkpoint's)")
    g.add_argument("--device", default=None, help="cpu | cuda | auto (default cpu)")
    g.add_argument("--noise", choices=("fixed", "fresh"), default=None,
                   help="one noise vector per agent and rollout (fixed, the paper) or a fresh one every step "
                        "(default: the checkpoint's sample_noise)")
    g.add_argument("--noise-scale", type=float, default=None, metavar="T",
                   help="sampling temperature: the noise is multiplied by T (default: the checkpoint's)")
    g.add_argument("--constraints", choices=("true", "false"), default=None,
                   help="displacement-space checkpoints: project vehicle/cyclist steps onto the kinematic motion "
                        "constraints (default: the checkpoint's sample_constraints)")
    g.add_argument("--safety-gap", type=float, default=None, metavar="M",
                   help="kinematic-space checkpoints: cap vehicle steps to keep M metres to the leader (0 = off; "
                        "default: the checkpoint's sample_safety_gap)")
    g.add_argument("--road-guard", choices=("true", "false"), default=None,
                   help="vehicle/cyclist steps never take the box further off the road (niva.sim.road_guard; "
                        "default: the checkpoint's sample_road_guard)")
    g.add_argument("--intention", default=None, metavar="K|ID=K,...",
                   help="fix the intention index for every agent (K) or per object id (ID=K,...)")
    g.add_argument("--aggressiveness", default=None, metavar="S|ID=S,...",
                   help="fix the style to S prior std along the checkpoint's aggressiveness direction "
                        "(fitted on the training split on first use; see README 'Sampling and control')")
    g.add_argument("--style-direction", default=None, metavar="JSON",
                   help="aggressiveness direction file (default: beside the checkpoint)")


def niva_policy_kwargs(args: argparse.Namespace) -> dict:
    """The NIVA options the user set (others are left to the policy's defaults)."""
    if getattr(args, "policy", None) != "niva":
        return {}
    return {k: getattr(args, k) for k in _OPTIONS if getattr(args, k, None) is not None}
