"""``generate_scenario``: one synthetic WOMD scenario, deterministic in (seed, split, index).

Seeding from the triple (not from a running generator) is what makes shards byte-identical whatever the number of
workers or the order in which scenarios are produced.
"""

from __future__ import annotations

import numpy as np
from waymo_open_dataset.protos import scenario_pb2

from niva.data.synth import assemble, corridor, junction, population
from niva.data.synth.traffic import TrafficSim

GENERATOR_VERSION = "1.3.0"
SPLITS = ("training", "validation", "testing")
SPLIT_ALIASES = {"train": "training", "val": "validation", "test": "testing"}
TEMPLATES = ("four_way", "t_junction", "multilane", "merge")
TEMPLATE_WEIGHTS = (0.35, 0.25, 0.2, 0.2)
BURN_IN_STEPS = 40
MIN_TRACKS = 8  # WOMD-like scenes hold at least this many tracks (when that many agents are asked for)


def _split_code(split: str) -> int:
    split = SPLIT_ALIASES.get(split, split)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose from {SPLITS}")
    return SPLITS.index(split)


def scenario_rng(seed: int, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), _split_code(split), int(index), 0x51A7]))


MIN_LANE_EDGE_CLEARANCE = 1.45  # m: half the widest vehicle plus lateral wander


def build_network(rng: np.random.Generator, template: str, small: bool = False, scale: float = 1.0):
    """A randomised road network; redrawn (a few times) when a lane centre passes too close to a road edge.
    ``scale`` multiplies the road lengths (arms, corridors)."""
    extra = {} if scale == 1.0 else {"scale": float(scale)}
    for _ in range(6):
        if template in ("four_way", "t_junction"):
            net = junction.build_junction(rng, template, small=small, **extra)
        else:
            net = corridor.TEMPLATE_BUILDERS[template](rng, small=small, **extra)
        if min(net.edge_clearance(ln) for ln in net.lanes.values()) >= MIN_LANE_EDGE_CLEARANCE:
            break
    return net


def generate_scenario(
    seed: int,
    split: str = "validation",
    index: int = 0,
    *,
    num_agents: int | None = None,
    template: str | None = None,
    small_map: bool = False,
    noise: bool = True,
    min_agents: int = 12,
    max_agents: int = 48,
    map_scale: float = 1.0,
    lane_segment_m: float | None = None,
) -> tuple[scenario_pb2.Scenario, list[dict]]:
    """One scenario (full 91 steps, whatever the split) and its latent rows (one dict per track).

    Options: ``num_agents`` fixes the agent count (8..64; default uniform in [min_agents, max_agents]);
    ``template`` one of TEMPLATES; ``small_map`` a compact road for tests; ``noise`` observation noise;
    ``map_scale`` multiplies the road lengths and ``lane_segment_m`` cuts the written lane centres into segments of
    about that length, as WOMD's map stores them (the ``womd`` profile: WOMD-sized scenes). Their defaults (1.0,
    None) leave every other profile's bytes unchanged.
    Use :func:`assemble.truncate_to_history` for the test-split view.
    """
    rng = scenario_rng(seed, split, index)
    if template is None:
        template = str(rng.choice(TEMPLATES, p=np.array(TEMPLATE_WEIGHTS)))
    elif template not in TEMPLATES:
        raise ValueError(f"unknown template {template!r}; choose from {TEMPLATES}")
    if num_agents is None:
        num_agents = int(rng.integers(min_agents, max_agents + 1))
    num_agents = int(np.clip(num_agents, 2, 128))
    net = build_network(rng, template, small=small_map, scale=map_scale)
    want = min(MIN_TRACKS, num_agents)
    for _ in range(4):
        agents = population.sample_population(net, rng, num_agents, BURN_IN_STEPS, assemble.NUM_STEPS)
        sim = TrafficSim(net, agents, rng, burn_in=BURN_IN_STEPS)
        sim.run(assemble.NUM_STEPS)
        if sum(any(st is not None for st in a.log_xy) for a in agents) >= want:
            break
        num_agents = int(num_agents * 1.5) + 2  # a crowded map dropped agents that found no room: draw more
    sid = assemble.scenario_id_for(seed, SPLIT_ALIASES.get(split, split), index)
    return assemble.assemble(net, agents, rng, sid, noise=noise, lane_segment_m=lane_segment_m)
