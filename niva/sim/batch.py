"""``SimBatch``: the padded, history-only view of several scenarios that every policy starts from.

The one place that pads ``ScenarioArrays`` into batch arrays for simulation. It holds only what a closed-loop
policy may see before the first simulated step: the 11 history steps of the sim agents (objects valid at step 10),
the map, and the traffic-signal states of the history steps. The logged future is attached only for policies that
declare ``uses_logged_future`` (the log-replay oracle), so a learned policy cannot read it by accident.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from niva.data.scenario import CURRENT_TIME_INDEX, ScenarioArrays, Tracks, TrafficSignals
from niva.sim.rollouts import NUM_FUTURE_STEPS

NUM_HISTORY_STEPS = CURRENT_TIME_INDEX + 1  # steps 0..10; step 10 is "now"
TOTAL_STEPS = NUM_HISTORY_STEPS + NUM_FUTURE_STEPS


def scenario_seed(seed: int, scenario_id: str) -> int:
    """A 63-bit seed for one scenario, from the run seed and the scenario id only.

    Why: rollouts must not depend on how scenarios are batched or split over workers, so every random draw of a
    policy for a scenario comes from a generator seeded with this value (never from a batch-wide generator).
    """
    digest = hashlib.sha256(f"{int(seed)}:{scenario_id}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def history_only(arrays: ScenarioArrays) -> ScenarioArrays:
    """``arrays`` cut to steps 0..10: tracks, timestamps and signal states.

    Static facts stay whole: the map, and which lanes are signal-controlled (``signals.lane_id``, the columns of the
    per-step states the runner hands out) with their stop points.
    """
    h = NUM_HISTORY_STEPS
    tr = arrays.tracks
    per_step = {name: getattr(tr, name)[:, :h].copy() for name in
                ("x", "y", "z", "heading", "vx", "vy", "length", "width", "height", "valid")}
    tracks = Tracks(object_id=tr.object_id, object_type=tr.object_type, **per_step)
    sig = arrays.signals
    signals = TrafficSignals(lane_id=sig.lane_id, state=sig.state[:h].copy(), stop_point=sig.stop_point)
    return arrays.replace(tracks=tracks, timestamps=arrays.timestamps[:h].copy(), signals=signals,
                          num_dynamic_map_states=min(arrays.num_dynamic_map_states, h))


@dataclass(frozen=True, eq=False)
class SimBatch:
    """``B`` scenarios, their sim agents padded to ``N`` (the largest count in the batch); world frame.

    Agent order within a scenario is the scenario's track order restricted to sim agents (the order of
    ``Rollouts.object_id``). Padding rows have ``agent_mask`` False, ``object_id`` -1 and zero states.
    """

    scenario_ids: tuple[str, ...]
    seeds: np.ndarray  # int64 [B]: scenario_seed(run seed, scenario id)
    object_id: np.ndarray  # int64 [B, N]
    object_type: np.ndarray  # int8 [B, N] (AgentType)
    agent_mask: np.ndarray  # bool [B, N]: a real sim agent (not padding)
    is_sdc: np.ndarray  # bool [B, N]
    is_eval_agent: np.ndarray  # bool [B, N]
    history: np.ndarray  # float32 [B, N, 11, 4]: x, y, z, heading at steps 0..10 (raw values where invalid)
    history_velocity: np.ndarray  # float32 [B, N, 11, 2]: vx, vy
    history_valid: np.ndarray  # bool [B, N, 11]
    size: np.ndarray  # float32 [B, N, 3]: length, width, height at step 10 (held for the future, as the metric does)
    scenarios: tuple[ScenarioArrays, ...]  # history-only arrays (map, signals, all tracks; whole for oracles)
    agent_track_index: np.ndarray  # int64 [B, N]: index into scenarios[b].tracks (-1 for padding)
    logged_future: np.ndarray | None = None  # float32 [B, N, 80, 4]: only for policies with uses_logged_future
    logged_future_valid: np.ndarray | None = None  # bool [B, N, 80]

    @property
    def batch_size(self) -> int:
        return len(self.scenario_ids)

    @property
    def max_agents(self) -> int:
        return int(self.object_id.shape[1])

    def num_agents(self, b: int) -> int:
        return int(self.agent_mask[b].sum())


def build_batch(scenarios: Sequence[ScenarioArrays], seeds: Sequence[int], include_future: bool = False) -> SimBatch:
    """Pad the sim agents of ``scenarios`` into one :class:`SimBatch` (``include_future`` only for oracles)."""
    if len(seeds) != len(scenarios):
        raise ValueError(f"{len(seeds)} seeds for {len(scenarios)} scenarios")
    for arr in scenarios:
        if arr.num_steps < NUM_HISTORY_STEPS:
            raise ValueError(f"scenario {arr.scenario_id}: {arr.num_steps} steps, need at least {NUM_HISTORY_STEPS}")
        if include_future and arr.num_steps < TOTAL_STEPS:
            raise ValueError(
                f"scenario {arr.scenario_id}: the policy replays the logged future but the data holds only "
                f"{arr.num_steps} steps (the test split has no future; use training/validation data)"
            )
    b_count = len(scenarios)
    index_lists = [np.flatnonzero(arr.is_sim_agent) for arr in scenarios]
    n = max([1] + [len(ix) for ix in index_lists])
    h = NUM_HISTORY_STEPS
    object_id = np.full((b_count, n), -1, np.int64)
    object_type = np.zeros((b_count, n), np.int8)
    mask = np.zeros((b_count, n), bool)
    is_sdc = np.zeros((b_count, n), bool)
    is_eval = np.zeros((b_count, n), bool)
    history = np.zeros((b_count, n, h, 4), np.float32)
    velocity = np.zeros((b_count, n, h, 2), np.float32)
    valid = np.zeros((b_count, n, h), bool)
    size = np.zeros((b_count, n, 3), np.float32)
    track_index = np.full((b_count, n), -1, np.int64)
    future = np.zeros((b_count, n, NUM_FUTURE_STEPS, 4), np.float32) if include_future else None
    future_valid = np.zeros((b_count, n, NUM_FUTURE_STEPS), bool) if include_future else None
    for b, (arr, ix) in enumerate(zip(scenarios, index_lists)):
        k = len(ix)
        tr = arr.tracks
        object_id[b, :k] = tr.object_id[ix]
        object_type[b, :k] = tr.object_type[ix]
        mask[b, :k] = True
        is_sdc[b, :k] = ix == arr.sdc_index
        is_eval[b, :k] = arr.is_eval_agent[ix]
        track_index[b, :k] = ix
        for f, name in enumerate(("x", "y", "z", "heading")):
            history[b, :k, :, f] = getattr(tr, name)[ix, :h]
            if future is not None:
                future[b, :k, :, f] = getattr(tr, name)[ix, h:TOTAL_STEPS]
        velocity[b, :k, :, 0] = tr.vx[ix, :h]
        velocity[b, :k, :, 1] = tr.vy[ix, :h]
        valid[b, :k] = tr.valid[ix, :h]
        if future_valid is not None:
            future_valid[b, :k] = tr.valid[ix, h:TOTAL_STEPS]
        for f, name in enumerate(("length", "width", "height")):
            size[b, :k, f] = getattr(tr, name)[ix, CURRENT_TIME_INDEX]
    return SimBatch(
        scenario_ids=tuple(arr.scenario_id for arr in scenarios),
        seeds=np.asarray([int(s) for s in seeds], np.int64),
        object_id=object_id, object_type=object_type, agent_mask=mask, is_sdc=is_sdc, is_eval_agent=is_eval,
        history=history, history_velocity=velocity, history_valid=valid, size=size,
        # an oracle (include_future) gets the whole arrays; every other policy sees the history only
        scenarios=tuple(arr if include_future else history_only(arr) for arr in scenarios),
        agent_track_index=track_index,
        logged_future=future, logged_future_valid=future_valid,
    )


@dataclass(frozen=True, eq=False)
class SignalSchedule:
    """The logged traffic-signal states of every step, held by the runner (never by the batch, so a policy cannot
    look ahead): at each step it hands the policy only that step's states."""

    states: tuple[np.ndarray, ...]  # per scenario int8 [T, L] (lanes as scenarios[b].signals.lane_id)
    num_steps: tuple[int, ...]  # per scenario: steps that have a dynamic map state in the data

    def at(self, step: int) -> tuple[np.ndarray | None, ...]:
        """Per scenario the int8 [L] states at absolute ``step``, or None where the data has none (test split)."""
        out: list[np.ndarray | None] = []
        for states, available in zip(self.states, self.num_steps):
            if step < available and step < states.shape[0]:
                state = states[step].copy()
                state.setflags(write=False)
                out.append(state)
            else:
                out.append(None)
        return tuple(out)


def signal_schedule(scenarios: Sequence[ScenarioArrays]) -> SignalSchedule:
    """The signal states of the full (not history-only) scenarios, for the runner."""
    return SignalSchedule(states=tuple(arr.signals.state for arr in scenarios),
                          num_steps=tuple(int(arr.num_dynamic_map_states) for arr in scenarios))
