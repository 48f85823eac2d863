"""``NivaPolicy``: a trained NIVA as a harness policy (``--policy niva --checkpoint PATH``).

The harness's runner owns the 10 Hz loop and hands over each step's traffic-signal states; this class only
translates between the harness's :class:`SimBatch` (sim agents, world frame) and the model's :class:`NivaBatch`
(every track the features keep, as context, world minus the SDC's position), and delegates every step to the
:class:`~niva.sim.sampler.ClosedLoopSampler` (spec section 7, key/value-cached, the scenario's 32 rollouts as one
batch). Tracks that are not sim agents (not valid at step 10) stay in the model batch as history context only.

All random draws of a scenario come from its runner seed, so its rollouts do not depend on batching or workers.
The policy never trains: a missing checkpoint is a one-line ``CheckpointMissing``; the jobs make the default one
first (``niva.jobs.prepare.ensure_default_checkpoint``).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np
import torch

from niva.data.features import attach_intention_labels, collate, scene_features
from niva.devices import resolve_device
from niva.model.checkpoint import load_checkpoint
from niva.model.config import ConfigError
from niva.sim.batch import NUM_HISTORY_STEPS, SimBatch
from niva.sim.policy import Policy, StepObservation
from niva.sim.sampler import ClosedLoopSampler, Controls, SamplerOptions, SamplerState, auto_rows_per_call


def _flag(value) -> bool:
    """A boolean option given as a bool or as text ("true" / "false", "1" / "0": from the command line)."""
    if isinstance(value, str):
        if value.lower() not in ("true", "false", "1", "0", "yes", "no"):
            raise ConfigError(f"expected true or false, got {value!r}")
        return value.lower() in ("true", "1", "yes")
    return bool(value)


class NivaPolicy(Policy):
    """NIVA closed-loop sampling behind the harness's :class:`Policy` interface.

    ``checkpoint``: a training checkpoint (or pass a ``model`` instance, e.g. in tests). ``n_map`` / ``n_agent``:
    run-time neighbourhood overrides (the ablation). ``noise``: ``fixed`` (paper) or ``fresh``, and ``noise_scale``
    (a temperature on ``nu``): default, the checkpoint's ``sample_noise`` / ``sample_temperature``. ``cached``: the
    key/value cache (``False`` re-encodes the past every step; same trajectories, slower). ``device``: cpu, cuda,
    or auto. ``intention`` / ``aggressiveness``: fix them for every agent (``"2"``) or per object id
    (``"101=2,205=0"``); aggressiveness is a scalar along the checkpoint's style direction (``niva.sim.control``;
    ``style_direction`` names its JSON, default beside the checkpoint, fitted on first use). Such runs are for
    research, not the leaderboard.
    """

    name = "niva"

    def __init__(self, checkpoint: str | os.PathLike | None = None, model=None, n_map: int | None = None,
                 n_agent: int | None = None, device: str | None = "cpu", noise: str | None = None, cached: bool = True,
                 noise_scale: float | None = None, constraints: bool | None = None,
                 safety_gap: float | None = None, road_guard: bool | str | None = None, rest_speed: float | None = None,
                 gap_brake: float | None = None, noise_rho: float | None = None,
                 road_guard_pivot: float | None = None, gap_heading: float | None = None,
                 centre_line_guard: bool | str | None = None, lane_keep: float | None = None,
                 lane_keep_dead_zone: float | None = None, red_light_brake: float | None = None,
                 intention: str | int | None = None, aggressiveness: str | float | None = None,
                 style_direction: str | os.PathLike | None = None, rows_per_call: int | None = None):
        self.device = resolve_device(device)
        if model is None:
            if checkpoint is None:
                raise ConfigError("the niva policy needs --checkpoint PATH (train one with `make train`)")
            model, _ = load_checkpoint(checkpoint, self.device)  # a missing file: CheckpointMissing, never training
        self.model = model.to(self.device).eval()
        self.checkpoint = None if checkpoint is None else str(checkpoint)
        cfg = self.model.cfg  # the checkpoint's own sampling defaults unless overridden
        self.options = SamplerOptions(noise=noise or cfg.sample_noise, cached=bool(cached), n_map=n_map,
                                      n_agent=n_agent, rows_per_call=rows_per_call,
                                      constraints=cfg.sample_constraints if constraints is None else _flag(constraints),
                                      safety_gap=float(cfg.sample_safety_gap if safety_gap is None else safety_gap),
                                      gap_brake=float(cfg.sample_gap_brake if gap_brake is None else gap_brake),
                                      road_guard=cfg.sample_road_guard if road_guard is None else _flag(road_guard),
                                      rest_speed=float(cfg.sample_rest_speed if rest_speed is None else rest_speed),
                                      noise_scale=float(cfg.sample_temperature if noise_scale is None else noise_scale),
                                      noise_rho=float(cfg.sample_noise_rho if noise_rho is None else noise_rho),
                                      road_guard_pivot=float(cfg.sample_road_guard_pivot if road_guard_pivot is None
                                                             else road_guard_pivot),
                                      gap_heading=float(cfg.sample_gap_heading if gap_heading is None else gap_heading),
                                      centre_line_guard=(cfg.sample_centre_line_guard if centre_line_guard is None
                                                         else _flag(centre_line_guard)),
                                      lane_keep=float(cfg.sample_lane_keep if lane_keep is None else lane_keep),
                                      lane_keep_dead_zone=float(cfg.sample_lane_keep_dead_zone if lane_keep_dead_zone
                                                                is None else lane_keep_dead_zone),
                                      red_light_brake=float(cfg.sample_red_light_brake if red_light_brake is None
                                                            else red_light_brake))
        from niva.sim.control import StyleDirection, ensure_style_direction, parse_per_agent

        self.intention = {k: int(v) for k, v in parse_per_agent(intention, int).items()}
        self.aggressiveness = parse_per_agent(aggressiveness, float)
        self.direction = None
        if self.aggressiveness:
            self.direction = (StyleDirection.load(style_direction) if style_direction is not None
                              else ensure_style_direction(self.model, self.checkpoint))

    @property
    def num_parameters(self) -> int:
        return int(sum(p.numel() for p in self.model.parameters()))

    # ------------------------------------------------------------------------------------------ interface
    def start(self, batch: SimBatch, num_rollouts: int, seeds: np.ndarray) -> dict[str, Any]:
        cfg = self.model.cfg
        n_sim = max(int(batch.agent_mask[b].sum()) for b in range(batch.batch_size))
        feat_cfg = cfg.replace(max_agents=max(cfg.max_agents, n_sim))  # every sim agent is simulated, whatever the cap
        scenes = [scene_features(arr, feat_cfg) for arr in batch.scenarios]
        if self.uses_logged_future and cfg.intention_labels != "none":  # infer as the model trained: with labels
            scenes = [attach_intention_labels(scene, arr) for scene, arr in zip(scenes, batch.scenarios)]
        nb = collate(scenes).to(self.device)
        # model row of each harness sim agent (SimBatch agent order = track order of the sim agents)
        index = np.zeros(batch.agent_track_index.shape, np.int64)
        for b, scene in enumerate(scenes):
            where = {int(t): j for j, t in enumerate(scene.track_index)}
            for i in range(batch.num_agents(b)):
                track = int(batch.agent_track_index[b, i])
                if track not in where:
                    raise RuntimeError(f"scenario {batch.scenario_ids[b]}: sim agent track {track} "
                                       f"(object {batch.object_id[b, i]}) is missing from the model features")
                index[b, i] = where[track]
        rows = self.options.rows_per_call or auto_rows_per_call(
            self.device, nb.agent_mask.shape[1], self.options.n_map or cfg.n_map, cfg.d_model)
        sampler = ClosedLoopSampler(self.model, dataclasses.replace(self.options, num_rollouts=num_rollouts,
                                                                    rows_per_call=rows))
        controls = self._latent_controls(nb)
        if controls is None and (self.intention or self.aggressiveness):
            from niva.sim.control import agent_controls

            ids = [arr.tracks.object_id[scene.track_index] for arr, scene in zip(batch.scenarios, scenes)]
            controls = agent_controls(nb, ids, self.model, intention=self.intention,
                                      aggressiveness=self.aggressiveness, direction=self.direction)
            controls = Controls(*(None if c is None else c.to(self.device) for c in
                                  (controls.intention, controls.style, controls.style_mask)))
        state = sampler.start(nb, [int(s) for s in seeds], controls=controls)
        from niva.sim.road_guard import scene_edge_segments

        maps = [arr.map for arr in batch.scenarios]
        if sampler.options.road_guard:  # the whole map's road edges, not only those among the model's map tokens
            edges = scene_edge_segments(maps, nb.origin)
            state = dataclasses.replace(state, road_edges=edges.repeat_rows(num_rollouts))
        if sampler.options.centre_line_guard:  # the same for the centre lines
            lines = scene_edge_segments(maps, nb.origin, centre_lines=True)
            state = dataclasses.replace(state, centre_lines=lines.repeat_rows(num_rollouts))
        if sampler.options.lane_keep > 0:  # the whole map's vehicle lanes, at full resolution
            from niva.sim.lane_keep import scene_lane_segments

            lanes = scene_lane_segments(maps, nb.origin)
            state = dataclasses.replace(state, lane_centres=lanes.repeat_rows(num_rollouts))
        return {"sampler": sampler, "state": state, "rows": torch.from_numpy(index).to(self.device),
                "origin": nb.origin.double(), "num_lanes": [s.sig_pose.shape[0] for s in scenes]}

    def _latent_controls(self, nb) -> Controls | None:
        """Latents every agent is given instead of drawn (None: drawn; the oracle subclass overrides this)."""
        return None

    def _signals(self, st: dict[str, Any], t: int, obs: StepObservation) -> torch.Tensor | None:
        """The harness's states of this step as [B, L] (lanes not given keep the state in use)."""
        if all(s is None for s in obs.signal_state):
            return None
        state: SamplerState = st["state"]
        cur = state.sig_state.reshape(state.B, state.R, *state.sig_state.shape[1:])[:, 0, NUM_HISTORY_STEPS + t].clone()
        for b, s in enumerate(obs.signal_state):
            if s is not None:
                n = min(len(s), st["num_lanes"][b], cur.shape[1])
                cur[b, :n] = torch.as_tensor(np.asarray(s[:n], np.int64), device=cur.device)
        return cur

    def step(self, st: dict[str, Any], t: int, obs: StepObservation) -> tuple[np.ndarray, dict[str, Any]]:
        sampler: ClosedLoopSampler = st["sampler"]
        pose, st["state"] = sampler.step(st["state"], self._signals(st, t, obs),
                                         predict_next=t + 1 < sampler.options.num_steps)
        B, R, _, _ = pose.shape
        rows = st["rows"]
        sim = pose.gather(2, rows[:, None, :, None].expand(B, R, rows.shape[1], 4)).double()
        sim[..., :3] += st["origin"][:, None, None, :]
        return sim.float().cpu().numpy(), st

    def describe(self) -> dict[str, Any]:
        cfg = self.model.cfg
        opt = self.options
        out = {**super().describe(), "checkpoint": self.checkpoint, "device": str(self.device), "noise": opt.noise,
               "cached": opt.cached, "rows_per_call": opt.rows_per_call, "noise_scale": opt.noise_scale,
               "constraints": opt.constraints, "safety_gap": opt.safety_gap,
               "road_guard": opt.road_guard, "rest_speed": opt.rest_speed, "action_space": cfg.action_space,
               "intention_prior": cfg.intention_prior,
               "n_map": opt.n_map or cfg.n_map, "n_agent": opt.n_agent or cfg.n_agent}
        if opt.gap_brake > 0:  # named only when on: rollout folders written before the option stay resumable
            out["gap_brake"] = opt.gap_brake
        if opt.noise_rho > 0:  # the same
            out["noise_rho"] = opt.noise_rho
        if opt.road_guard and opt.road_guard_pivot > 0:  # the same
            out["road_guard_pivot"] = opt.road_guard_pivot
        if opt.safety_gap > 0 and opt.gap_heading < 180.0:  # the same
            out["gap_heading"] = opt.gap_heading
        if opt.centre_line_guard:  # the same
            out["centre_line_guard"] = True
        if opt.lane_keep > 0:  # the same
            out["lane_keep"] = opt.lane_keep
            out["lane_keep_dead_zone"] = opt.lane_keep_dead_zone
        if opt.red_light_brake > 0:  # the same
            out["red_light_brake"] = opt.red_light_brake
        if self.intention:
            out["intention"] = {("all" if k is None else str(k)): v for k, v in self.intention.items()}
        if self.aggressiveness:
            out["aggressiveness"] = {("all" if k is None else str(k)): v for k, v in self.aggressiveness.items()}
        return out


class NivaOracleLatentsPolicy(NivaPolicy):
    """NIVA with every agent's intention and style inferred from its LOGGED future (the E-step's ``argmax q(z)``,
    for a model trained with weak intention labels the posterior it trained with, labels included, and ``E q(b)``;
    ``niva.sim.control.infer_factors``), the dynamics sampled as usual: a diagnostic bound on what
    a perfect intention/style prior would give (README "Levers"). It reads the log, so it is an oracle (not
    closed-loop compliant, never a submission) and not among eval-val's default policies."""

    name = "niva-oracle-latents"
    uses_logged_future = True

    def _latent_controls(self, nb) -> Controls:
        from niva.sim.control import infer_factors

        return infer_factors(self.model, nb).controls()
