"""``NivaConfig``: every hyper-parameter of the NIVA model and its training, in one frozen dataclass.

Defaults are the paper's setting (``../shared/NIVA-SPEC.md`` sections 4 and 6): ``d_model`` 128, one adaptive-norm
block, ``n_map`` 128, ``n_agent`` 5, ``K`` 6 intentions, dropout 0.1, AdamW 2e-4 with 1000 warm-up steps and cosine
decay to 3e-7, batch 12 - about 1.0 M parameters. Values the paper does not give are marked [choice] here and in the
README. ``dataclasses.replace(cfg, n_map=64)`` gives an ablation variant; ``NivaConfig.profile("cpu")`` is the small
profile ``make train`` uses; ``from_yaml`` / ``to_yaml`` round-trip the files in ``configs/``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from niva.data.lane_graph import MANOEUVRES
from niva.errors import NivaError

# The sampling defaults a checkpoint carries: read at sampling time only, so they never change the trained function
# (a resume may change them; the config fingerprint leaves them out).
SAMPLING_FIELDS = frozenset({"sample_noise", "sample_temperature", "sample_constraints", "sample_safety_gap",
                             "sample_road_guard", "sample_rest_speed", "sample_gap_brake",
                             "sample_noise_rho", "sample_road_guard_pivot", "sample_gap_heading",
                             "sample_centre_line_guard", "sample_lane_keep", "sample_lane_keep_dead_zone",
                             "sample_red_light_brake"})



# Fields added after models were trained and cached under a hash of the whole config (the shipped checkpoint's
# provenance, the ablation jobs' model cache): ``NivaConfig.hashed_fields`` leaves each out while it holds its
# default, so those models keep their fingerprints. A new field with a default that changes nothing goes here.
HASH_OPTIONAL_FIELDS = frozenset({"estep_goal_weight", "goal_means", "sample_gap_brake", "sample_noise_rho",
                                  "sample_road_guard_pivot", "style_free_bits_in_finetune", "sample_gap_heading",
                                  "sample_centre_line_guard", "speed_limit_features", "finetune_style",
                                  "sample_lane_keep", "sample_lane_keep_dead_zone", "intention_labels",
                                  "estep_likelihood_weight", "sample_red_light_brake",
                                  "goal_end_speed"})
GOAL_MEANS = ("free", "anchored")  # NivaConfig.goal_means (niva.model.goals.goal_components)
INTENTION_LABELS = ("none", "lane_graph")  # NivaConfig.intention_labels


class ConfigError(ValueError, NivaError):
    """A NIVA config (YAML, profile or override) that names an unknown field or an impossible value."""

@dataclass(frozen=True)
class NivaConfig:
    # ---------------------------------------------------------------- scenario geometry (WOMD, 10 Hz)
    num_history: int = 11  # T_h: steps 0..10 observed; index 10 is "now" (the recognition model's summary step).
    num_future: int = 80  # T_p: steps simulated in closed loop.
    dt: float = 0.1  # s per step.

    # ---------------------------------------------------------------- widths and depth
    d_model: int = 128  # D: the common token width (paper).
    n_heads: int = 4  # [choice] attention heads (head width 32).
    mlp_ratio: float = 2.0  # [choice] feed-forward hidden = mlp_ratio * D (sized so the default model is ~1.0 M).
    n_temporal_layers: int = 2  # [choice] causal temporal self-attention blocks (open-loop prior).
    n_blocks: int = 1  # adaptive-norm (closed-loop) blocks (paper default 1; ablation 1/2/3).
    dropout: float = 0.1  # paper.

    # ---------------------------------------------------------------- latent variables
    num_intentions: int = 6  # K: intentions z ~ Cat(pi), a learned codebook (paper).
    # [choice beyond the paper] "global": the paper's one Cat(pi) for every agent; "conditional": p(z | O_<=Th, M)
    # from the agent's current token and its nearest map/signal tokens, trained by KL(q(z) || p(z | ...)).
    intention_prior: str = "global"
    style_dim: int = 16  # dimension of the style b ~ N(0, I) [choice, the spec suggests 16].
    adaln_intention: bool = True  # [choice] the adaLN modulation reads style AND intention (spec: "and intention").

    # ---------------------------------------------------------------- neighbours (run-time overridable)
    n_map: int = 128  # map/signal elements each agent-step attends to (paper; ablation 64/128/256).
    n_agent: int = 5  # other agents at the same step each agent attends to (paper; ablation 2/5).
    temporal_window: int = 32  # [choice] causal window of the temporal attention in steps (keeps memory N*T*W).

    # ---------------------------------------------------------------- relative space-time encoding
    fourier_features: int = 32  # [choice] random frequencies per input scalar (gamma has 2 * 4 * this features).
    fourier_sigma: float = 1.0  # [choice] F ~ N(0, sigma^2), fixed at initialisation.
    rel_distance_scale: float = 20.0  # [choice] m: |d_ij| is divided by this before gamma.
    rel_time_scale: float = 1.0  # [choice] s: dt_ij is divided by this before gamma.

    # ---------------------------------------------------------------- inputs
    map_spacing: float = 1.0  # [choice] m: polylines are resampled to this point spacing.
    # [choice beyond the paper] add "what lies ahead" to every agent token: leader gap and closing speed, red stop
    # line ahead (niva.data.features.context_features). False = the paper's agent features only.
    leader_features: bool = False
    # [choice beyond the paper] add the nearest matching lane's lateral offset, heading error and the lane
    # direction ahead to every agent token (niva.data.features.lane_features). False = the paper's.
    lane_features: bool = False
    # [choice beyond the paper] the lanes' speed limits (Scenario map LaneCenter.speed_limit_mph): a last column of
    # every map token (0 off lanes) and, with the lane features, the nearest matching lane's limit on every agent
    # token. Why: a driver's free-flow speed follows the posted limit, which the poses alone never show, so the model
    # must guess over 8 s whether a car will speed up. False = the paper's map tokens (points and length only).
    speed_limit_features: bool = False
    map_points_per_token: int = 8  # [choice] resampled points per map token (one polyline segment, ~7 m).
    max_map_tokens: int = 2048  # [choice] map tokens kept per scene (those nearest the agents' current positions).
    max_agents: int = 128  # [choice] tracks kept per scene in training (sim agents first, then nearest).
    num_agent_types: int = 5  # AgentType enum 0..4.
    num_map_types: int = 20  # map token type vocabulary (features.MAP_TOKEN_TYPES).
    num_signal_states: int = 9  # SignalState enum 0..8.

    # ---------------------------------------------------------------- emission p(o | s) = N(A s, eps^2 I)
    action_dim: int = 4  # o = (dx, dy, dz, dheading) in the agent's own frame [choice].
    # [choice beyond the paper] "displacement" (the paper's per-step (dx, dy, dz, dheading) for every agent) or
    # "kinematic": vehicles and cyclists emit the change of their longitudinal step instead of the step, with a
    # no-slip lateral step, no reversing and a curvature bound (niva.model.actions; README "Levers").
    action_space: str = "displacement"
    kinematic_dv_scale: float = 0.02  # [choice] m: the kinematic dv = dx_t - dx_{t-1} is divided by this.
    action_scale: tuple[float, ...] = (1.0, 0.1, 0.05, 0.05)  # [choice] o is divided by this (units m, m, m, rad).
    emission_eps: float = 0.01  # [choice] eps in normalised action units.
    emission_bias: bool = True  # [choice] A has a bias.
    min_log_var: float = -12.0  # clamp of the latent log-variances (numerical floor).
    max_log_var: float = 6.0

    # ---------------------------------------------------------------- sampling (run-time defaults of the checkpoint)
    sample_noise: str = "fixed"  # spec section 7: one nu per agent and rollout (paper) or "fresh" every step [choice]
    sample_temperature: float = 1.0  # [choice] nu is multiplied by this (1 = the model's own distribution)
    # [choice beyond the paper] fresh noise: lag-one correlation of the steps' nu (AR(1), standard normal at every
    # step; 0 = independent steps; niva.sim.sampler.ar1_noise).
    sample_noise_rho: float = 0.0
    # [choice beyond the paper] displacement space only: project each sampled step of a vehicle / cyclist onto the
    # motion constraints of the kinematic space (no slip, bounded curvature, no reversing beyond jitter).
    sample_constraints: bool = False
    # [choice beyond the paper] kinematic space: cap a vehicle's step to keep this bumper gap (m) to its leader;
    # 0 = off (the learned model alone). A rule, not learned: measured as a lever.
    sample_safety_gap: float = 0.0
    # [choice beyond the paper] with the safety gap: brake for the leader in time instead of stopping at the gap in
    # one step - a vehicle's speed is capped where braking at this many m/s^2 (after one step) would no longer stop
    # it at the gap behind a leader braking as hard (Gipps' safe speed). 0 = the last-moment cap alone. A rule.
    sample_gap_brake: float = 0.0
    # [choice beyond the paper] with the safety gap: the largest heading difference (degrees) at which an agent
    # ahead counts as the leader; 180 = any agent in the straight corridor (niva.sim.sampler.SamplerOptions).
    sample_gap_heading: float = 180.0
    # [choice beyond the paper] a vehicle's / cyclist's step never takes its box further off the road than it is
    # (niva.sim.road_guard). A rule, not learned: measured as a lever; False = the learned model alone.
    sample_road_guard: bool = False
    # [choice beyond the paper] with the road guard: its alternatives may also hold the heading and turn the box
    # about a point this fraction of its length behind the centre (a car's rear axle, 0.3); 0 = about the centre only.
    sample_road_guard_pivot: float = 0.0
    # [choice beyond the paper] a vehicle's / cyclist's step never takes its box further across a solid yellow centre
    # line (niva.sim.road_guard). A rule like the road guard; False = not checked.
    sample_centre_line_guard: bool = False
    # [choice beyond the paper] a vehicle more than ``sample_lane_keep_dead_zone`` m off the centre of the lane
    # running its way is steered back, its sampled heading change blended towards a pure-pursuit one with up to this
    # weight per step (niva.sim.lane_keep). A rule like the road guard; 0 = off (the learned model alone).
    sample_lane_keep: float = 0.0
    sample_lane_keep_dead_zone: float = 0.15
    # [choice beyond the paper] a vehicle / cyclist with a red stop line ahead in its lane that it can still stop at
    # braking at up to twice this (m/s^2) is capped to stop before it, braking at this in time (Gipps' safe speed,
    # as the safety gap; niva.sim.sampler.Sampler._stop_at_red). A rule like the road guard; 0 = off.
    sample_red_light_brake: float = 0.0
    # [choice beyond the paper] a pedestrian whose expected step is slower than this (m/s) stands still instead of
    # taking the noisy sample (niva.sim.sampler.Sampler._hold_at_rest). A rule: measured as a lever; 0 = off.
    sample_rest_speed: float = 0.0

    # ---------------------------------------------------------------- training (variational EM)
    # [choice beyond the paper] against posterior collapse of the style: KL(q(b) || N(0, I)) below this many nats per
    # agent costs nothing (free bits); 0 = the paper's plain KL.
    style_free_bits: float = 0.0
    # [choice beyond the paper] whether the free bits also apply in the closed-loop fine-tuning stage. False: the
    # fine-tuning pays the full KL(q(b) || N(0, I)) (with free bits there the style KL grew without bound over 900
    # fine-tuning steps: README, "Both minADE levers at once diverge"); True keeps them in both stages.
    style_free_bits_in_finetune: bool = True
    # [choice beyond the paper] the style the fine-tuning's guided rollouts drive with: "inferred", each agent's
    # E q(b) of its log (as first built); "prior", a draw from N(0, I), as sampling does - so the decoder is not
    # trained on states only styles far from the prior produce (README, "Fine-tuning with the style of the prior").
    finetune_style: str = "inferred"
    # [choice beyond the paper] against dead intentions (a hard E-step can give every agent to one code): every this
    # many steps, a code the E-step gave fewer than 1/(4K) of the agents since the last check restarts as a perturbed
    # copy of the most used one (k-means style splitting, Niva.reset_dead_intentions); 0 = off (the paper).
    intention_reset_every: int = 0
    estep_use_prior: bool = False  # [choice] q(z) = softmax(loglik) as the spec; True adds log pi.
    # [choice beyond the paper] the weight of the open-loop log-likelihood of the logged steps in the E-step (1 = the
    # spec). Summed over ~80 teacher-forced steps it is tens of nats that follow whatever separates one agent's next
    # steps from another's, not its manoeuvre (README "Against the collapse"); 0 leaves q(z) to the prior and the goal
    # (with estep_use_prior and estep_goal_weight: the posterior of z given the history, the map and the end pose).
    estep_likelihood_weight: float = 1.0
    # [choice beyond the paper] weak labels for the intention: "lane_graph" reads each training vehicle's and
    # cyclist's logged future off the map's lane graph (niva.data.lane_graph.manoeuvre_labels: turn left /
    # straight / turn right / lane change left / right / stop) and sets q(z) to that code where there is a label
    # (the E-step keeps the undecided rest), so code k means manoeuvre k instead of collapsing; needs
    # num_intentions >= 6. "none": the paper's unsupervised E-step for every agent.
    intention_labels: str = "none"
    # [choice beyond the paper] the goal lever (niva.model.goals): the E-step adds this weight times the log-density
    # of the agent's logged end pose under each intention's goal (a head on the history and map, trained on the
    # assigned intention's goal), so intentions sort agents by where they go; 0 = the paper's E-step.
    estep_goal_weight: float = 0.0
    # [choice beyond the paper] with the goal lever, how the K goal means are made (niva.model.goals.goal_components):
    # "free", each intention's mean its own head output; "anchored", a learned anchor per intention plus one context
    # offset shared by all, so a code is the same displacement in every scene.
    goal_means: str = "free"
    # [choice beyond the paper] with the goal lever, the goal also holds the agent's speed at its last step
    # (niva.model.goals.goal_target), so "stop" is told from "goes on" by how it ends, not only where.
    goal_end_speed: bool = False
    open_loop_nll_weight: float = 0.0  # [choice] extra weight on the open-loop prior NLL (spec: 0).
    batch_size: int = 12  # scenarios per optimiser step, over all processes (paper: 12 on 4 GPUs).
    lr: float = 2e-4
    min_lr: float = 3e-7
    warmup_steps: int = 1000
    max_steps: int = 0  # 0 = epochs * steps_per_epoch.
    epochs: int = 20
    weight_decay: float = 0.01  # on linear-layer weights only.
    # [choice beyond the paper] closed-loop fine-tuning (niva.model.finetune): after the teacher-forced schedule,
    # this many steps on guided rollouts (closest of `finetune_candidates` samples to the log at every step) with
    # recovery targets, at a constant learning rate `finetune_lr`. 0 = the paper's teacher forcing only.
    finetune_steps: int = 0
    finetune_candidates: int = 8
    finetune_lr: float = 2e-4
    # "best": train on the executed closest-of-K action itself (a plausible step on the model's own support);
    # "recovery": on the step from the rolled-out state straight to the logged next pose (can be a jump)
    finetune_target: str = "best"
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float = 1.0  # [choice] global gradient-norm clip.
    amp: bool = True  # bf16 autocast on CUDA (ignored on CPU).
    grad_checkpoint: bool = False  # recompute block activations in backward (memory for compute).
    checkpoint_every: int = 1000  # steps between checkpoints (and at the end).
    eval_every: int = 1000  # steps between validation-NLL evaluations (and at the end).
    eval_scenarios: int = 256  # validation scenarios per evaluation (0 = all).
    log_every: int = 20
    num_workers: int = 2  # DataLoader workers per process.
    seed: int = 0

    def __post_init__(self) -> None:
        if self.action_space not in ("displacement", "kinematic"):
            raise ConfigError(f"action_space must be 'displacement' (paper) or 'kinematic', got {self.action_space!r}")
        if self.finetune_target not in ("best", "recovery"):
            raise ConfigError(f"finetune_target must be 'best' or 'recovery', got {self.finetune_target!r}")
        if self.finetune_style not in ("inferred", "prior"):
            raise ConfigError(f"finetune_style must be 'inferred' or 'prior', got {self.finetune_style!r}")
        if self.sample_noise not in ("fixed", "fresh"):
            raise ConfigError(f"sample_noise must be 'fixed' (paper) or 'fresh', got {self.sample_noise!r}")
        if not 0.0 <= self.sample_road_guard_pivot <= 0.5:
            raise ConfigError(f"sample_road_guard_pivot must be in [0, 0.5] (of the box length), got "
                              f"{self.sample_road_guard_pivot}")
        if not 0.0 <= self.sample_noise_rho < 1.0:
            raise ConfigError(f"sample_noise_rho must be in [0, 1), got {self.sample_noise_rho}")
        if not 0.0 <= self.sample_lane_keep <= 1.0 or self.sample_lane_keep_dead_zone <= 0:
            raise ConfigError(f"sample_lane_keep must be in [0, 1] and sample_lane_keep_dead_zone > 0 (m), got "
                              f"{self.sample_lane_keep}, {self.sample_lane_keep_dead_zone}")
        if self.sample_red_light_brake < 0:
            raise ConfigError(f"sample_red_light_brake must be >= 0 (m/s^2; 0 = off), got "
                              f"{self.sample_red_light_brake}")
        if not 0.0 <= self.sample_gap_heading <= 180.0:
            raise ConfigError(f"sample_gap_heading must be in [0, 180] degrees, got {self.sample_gap_heading}")
        if self.estep_likelihood_weight < 0:
            raise ConfigError(f"estep_likelihood_weight must be >= 0 (1 = the spec's E-step), got "
                              f"{self.estep_likelihood_weight}")
        if self.estep_likelihood_weight == 0 and not self.estep_use_prior and self.estep_goal_weight == 0:
            raise ConfigError("estep_likelihood_weight 0 leaves the E-step nothing to read: set estep_use_prior "
                              "and/or estep_goal_weight > 0")
        if self.estep_goal_weight < 0:
            raise ConfigError(f"estep_goal_weight must be >= 0 (0 = the paper's E-step), got {self.estep_goal_weight}")
        if self.goal_means not in GOAL_MEANS:
            raise ConfigError(f"goal_means must be one of {GOAL_MEANS}, got {self.goal_means!r}")
        if self.intention_labels not in INTENTION_LABELS:
            raise ConfigError(f"intention_labels must be one of {INTENTION_LABELS} ('none' = the paper), "
                              f"got {self.intention_labels!r}")
        if self.intention_labels == "lane_graph" and self.num_intentions < len(MANOEUVRES):
            raise ConfigError(f"intention_labels='lane_graph' needs num_intentions >= {len(MANOEUVRES)} (one code per "
                              f"manoeuvre: {', '.join(MANOEUVRES)}), got {self.num_intentions}")
        if self.intention_prior not in ("global", "conditional"):
            raise ConfigError(f"intention_prior must be 'global' (paper) or 'conditional', "
                              f"got {self.intention_prior!r}")

    # -------------------------------------------------------------------------------------------- helpers
    @property
    def current_index(self) -> int:
        return self.num_history - 1

    @property
    def num_steps(self) -> int:
        return self.num_history + self.num_future

    def replace(self, **changes: Any) -> "NivaConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    def hashed_fields(self) -> dict[str, Any]:
        """``to_dict`` less the :data:`HASH_OPTIONAL_FIELDS` that hold their defaults: what a fingerprint hashes."""
        return {k: v for k, v in self.to_dict().items()
                if k not in HASH_OPTIONAL_FIELDS or v != _FIELD_DEFAULTS[k]}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "NivaConfig":
        return cls(**_field_values(values))

    @classmethod
    def from_yaml(cls, path: str | Path) -> "NivaConfig":
        """Read a YAML file of field overrides (a top-level ``model:`` / ``train:`` split is also accepted)."""
        return cls._from_file(path, _yaml_fields(path))

    @classmethod
    def _from_file(cls, path: str | Path, fields: dict[str, Any]) -> "NivaConfig":
        try:
            return cls.from_dict(fields)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{path}: {exc}") from None

    @classmethod
    def from_overrides(cls, profile: str = "paper", config_file: str | Path | None = None,
                       overrides: Mapping[str, Any] | None = None) -> "NivaConfig":
        """The one way a job builds its config: the named profile, then every field the YAML ``config_file`` names
        (even one equal to a paper default: the file wins over the profile), then ``overrides`` (command-line
        flags, an ablation cell's axes). Unknown fields and impossible values raise :class:`ConfigError`."""
        cfg = cls.profile(profile)
        if config_file is not None:
            named = _yaml_fields(config_file)
            from_file = cls._from_file(config_file, named)  # names the file in its errors
            cfg = cfg.replace(**{k: getattr(from_file, k) for k in named})
        if overrides:
            cfg = cfg.replace(**_field_values(overrides))
        return cfg

    def to_yaml(self, path: str | Path | None = None) -> str:
        text = yaml.safe_dump(self.to_dict(), sort_keys=False)
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def profile(cls, name: str) -> "NivaConfig":
        """Named profiles: ``paper`` (the defaults) and ``cpu`` (small model and schedule for ``make train``)."""
        if name == "paper":
            return cls()
        if name == "cpu":
            return cls(**CPU_PROFILE)
        if name == "tiny":
            return cls(**TINY_PROFILE)
        raise ConfigError(f"unknown profile {name!r}; choose paper, cpu or tiny")


_FIELD_DEFAULTS = {f.name: f.default for f in dataclasses.fields(NivaConfig)}


def _field_values(values: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` checked against the field names, YAML lists made the tuples the dataclass holds."""
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(NivaConfig)})
    if unknown:
        raise ConfigError(f"unknown NivaConfig field(s): {', '.join(unknown)}")
    return {k: (tuple(v) if isinstance(v, list) else v) for k, v in values.items()}


def _yaml_fields(path: str | Path) -> dict[str, Any]:
    """The fields a YAML config file names, a top-level ``model:`` / ``train:`` split flattened."""
    data = yaml.safe_load(Path(path).read_text()) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of NivaConfig fields, got {type(data).__name__}")
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if key in ("model", "train") and isinstance(value, dict):
            flat.update(value)
        else:
            flat[key] = value
    return flat


# The CPU profile (`make train`, the shipped models/niva_cpu.pt): a narrower model trained for about an hour on 2
# cores, with the levers that made it a simulator on the synthetic benchmark (README "NIVA as a simulator"): the
# kinematic action space, the conditional intention prior, leader and lane features, closed-loop fine-tuning, fresh
# sampling noise, the 2 m safety gap with braking in time (3 m/s^2), the road-keeping rule and the pedestrian rest
# rule at sampling time. `paper` keeps the paper's choices.
CPU_PROFILE: dict[str, Any] = dict(
    action_space="kinematic",
    intention_prior="conditional",
    leader_features=True,
    lane_features=True,
    sample_noise="fresh",
    sample_safety_gap=2.0,
    sample_gap_brake=3.0,
    sample_road_guard=True,
    sample_rest_speed=0.3,
    sample_lane_keep=0.5,
    sample_gap_heading=90.0,
    sample_red_light_brake=3.0,
    intention_labels="lane_graph",
    estep_likelihood_weight=0.0,
    estep_use_prior=True,
    estep_goal_weight=1.0,
    finetune_steps=900,
    finetune_candidates=8,
    finetune_lr=2e-4,
    d_model=32,
    n_heads=2,
    n_temporal_layers=2,
    n_map=16,
    n_agent=4,
    temporal_window=10,
    fourier_features=8,
    max_map_tokens=256,
    max_agents=24,
    batch_size=4,
    lr=2e-3,
    min_lr=2e-5,
    warmup_steps=60,
    max_steps=1600,
    checkpoint_every=100,
    eval_every=200,
    eval_scenarios=24,
    log_every=10,
    num_workers=0,
    dropout=0.0,
    amp=False,
)

# Unit-test size: seconds per step on one core.
TINY_PROFILE: dict[str, Any] = dict(
    d_model=32,
    n_heads=2,
    mlp_ratio=2.0,
    n_temporal_layers=1,
    n_map=8,
    n_agent=2,
    temporal_window=8,
    fourier_features=4,
    max_map_tokens=64,
    max_agents=8,
    num_intentions=3,
    style_dim=4,
    batch_size=2,
    lr=3e-3,
    min_lr=1e-4,
    warmup_steps=5,
    max_steps=40,
    num_workers=0,
    dropout=0.0,
    amp=False,
    checkpoint_every=20,
    eval_every=20,
    eval_scenarios=2,
    log_every=5,
)
