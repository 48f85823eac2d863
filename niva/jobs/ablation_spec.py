"""The ablation job spec: one YAML file under ``bench/ablations/`` -> one validated, frozen ``AblationSpec``.

Why a spec file and not flags: an ablation is only worth something if someone else can rerun it and get the same
table, so everything that decides the numbers (grid, data, training budget, rollouts, metric config, engine,
seeds) lives in one reviewed file, and its hash goes into the provenance of every result. A spec holds a
``profiles`` mapping (``quick``, ``paper``, ...) of overrides that are deep-merged over the base before
validation, so the two profiles cannot drift apart in anything they do not deliberately change.

Errors name the file and the dotted field (``bench/ablations/blocks.yaml: train.max_steps: expected an integer
>= 1, got 'ten'``), because a typo in a spec should cost seconds, not a failed overnight job.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from niva.errors import NivaError

# Axis prefix -> which stage the value goes to. train.* axes change the trained model (one model per value);
# eval.* axes change only the evaluation of a model (the neighbourhood ablation: one model, many evaluations).
AXIS_STAGES = ("train", "eval")
# eval.* axes the evaluation stage understands (run-time arguments of the NIVA policy).
EVAL_AXES = ("n_map", "n_agent")
# train.* axes handled by the job itself rather than passed to NivaConfig.
TRAIN_JOB_AXES = ("data_ratio",)
ENGINES = ("fast", "official", "auto")
DATA_SOURCES = ("synth", "womd")
DEVICES = ("auto", "cpu", "cuda")

# Metric columns a table or plot may name: the aggregate names of the harness (docs/ARCHITECTURE.md) plus the
# figures the ablation job measures itself.
AGGREGATE_METRICS = (
    "realism_meta_metric",
    "kinematic_metrics",
    "interactive_metrics",
    "map_based_metrics",
    "min_ade",
    "simulated_collision_rate",
    "simulated_offroad_rate",
    "simulated_traffic_light_violation_rate",
)
JOB_METRICS = (
    "ms_per_scenario",
    "cpu_ms_per_scenario",
    "num_parameters",
    "peak_train_memory_mb",
    "train_wall_s",
)
KNOWN_METRICS = AGGREGATE_METRICS + JOB_METRICS


class SpecError(ValueError, NivaError):
    """A job spec is missing, does not parse, or has an invalid field (the message names file and field)."""


@dataclass(frozen=True)
class DataSpec:
    """Where the scenarios come from. ``synth``: generated on first use into ``synth_dir``; ``womd``: a real
    download laid out as Waymo ships it (``womd_dir/training``, ``womd_dir/validation``)."""

    source: str = "synth"
    synth_dir: str = "data/synth"
    synth_profile: str = "default"
    synth_seed: int = 0
    womd_dir: str | None = None
    train_split: str = "training"
    val_split: str = "validation"
    cache_dir: str | None = None  # the preprocessed training cache (default: data/cache/<name of the data dir>)
    max_val_scenarios: int | None = None
    workers: int = 2  # processes for generating and preprocessing


@dataclass(frozen=True)
class TrainSpec:
    """How each model is trained. ``config`` overrides ``NivaConfig`` fields; ``profile`` names the trainer's own
    profile (``cpu``, ``paper``); ``launcher`` documents the multi-GPU command of the paper profile."""

    profile: str = "cpu"
    config: dict[str, Any] = field(default_factory=dict)
    max_steps: int | None = None
    epochs: float | None = None
    batch_size: int | None = None
    device: str = "auto"
    launcher: str | None = None
    tensorboard: bool = True
    torch_threads: int | None = None  # torch.set_num_threads for training (None: PyTorch's default)
    isolate: bool = True  # train each model in a fresh process: a clean memory baseline, and a crash is contained


@dataclass(frozen=True)
class EvalSpec:
    """How each cell is evaluated: closed-loop rollouts of the trained NIVA policy, scored with a metric config.
    ``workers``: scoring processes (official engine); ``batch_size``: scenarios simulated together."""

    rollouts: int = 32
    metric_config: str = "2024"
    engine: str = "auto"
    device: str = "auto"
    workers: int = 1
    batch_size: int = 8
    warmup_scenarios: int = 1
    torch_threads: int | None = None  # torch.set_num_threads while rolling out (recorded with ms/scenario)


@dataclass(frozen=True)
class ReportSpec:
    """What the table and plot show. ``published`` names a table of ``niva.wosac.published``;
    ``published_keys`` maps our grid axes to that table's keys where the names differ."""

    metrics: tuple[str, ...] = ("realism_meta_metric", "min_ade")
    published: str | None = None
    published_keys: dict[str, str] = field(default_factory=dict)
    plot_x: str | None = None
    plot_series: str | None = None
    plot_metrics: tuple[str, ...] = ()
    caption: str = ""


@dataclass(frozen=True)
class AblationSpec:
    """One ablation job, resolved for one profile. ``grid`` maps ``train.<field>`` / ``eval.<field>`` axes to the
    values to sweep; every combination x every seed is a cell."""

    name: str
    title: str
    grid: dict[str, tuple[Any, ...]]
    seeds: tuple[int, ...]
    data: DataSpec
    train: TrainSpec
    eval: EvalSpec
    report: ReportSpec
    profile: str
    source: str
    description: str = ""

    def to_json_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples -> lists); the thing that is hashed."""
        return json.loads(json.dumps(dataclasses.asdict(self), default=list))

    def spec_hash(self) -> str:
        """sha256 of the resolved spec (profile applied), independent of key order and of the file's path."""
        payload = self.to_json_dict()
        payload.pop("source", None)
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()

    @property
    def train_axes(self) -> tuple[str, ...]:
        return tuple(a for a in self.grid if a.startswith("train."))

    @property
    def eval_axes(self) -> tuple[str, ...]:
        return tuple(a for a in self.grid if a.startswith("eval."))


_SECTIONS: dict[str, type] = {"data": DataSpec, "train": TrainSpec, "eval": EvalSpec, "report": ReportSpec}
_TOP_LEVEL = {"name", "title", "description", "grid", "seeds", "profiles", *_SECTIONS}
_ENV = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


def deep_merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """``override`` over ``base``, recursing into mappings; lists and scalars are replaced whole."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _expand_env(value: Any, where: str, fail: "_Fail") -> Any:
    """``${VAR}`` / ``${VAR:-default}`` in strings, so the paper profile takes WOMD paths from the environment."""
    if isinstance(value, dict):
        return {k: _expand_env(v, f"{where}.{k}" if where else str(k), fail) for k, v in value.items()}
    if isinstance(value, list):
        return [_expand_env(v, f"{where}[{i}]", fail) for i, v in enumerate(value)]
    if not isinstance(value, str):
        return value

    def substitute(match: re.Match) -> str:
        name, default = match.group(1), match.group(2)
        if name in os.environ and os.environ[name] != "":
            return os.environ[name]
        if default is not None:
            return default
        fail(where, f"needs the environment variable {name} (e.g. `make ... {name}=/path`), which is not set")
        return ""

    return _ENV.sub(substitute, value)


class _Fail:
    def __init__(self, source: str):
        self.source = source

    def __call__(self, where: str, message: str) -> None:
        raise SpecError(f"{self.source}: {where}: {message}")


def _int(value: Any, where: str, fail: _Fail, *, minimum: int | None = None, optional: bool = False) -> int | None:
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        fail(where, f"expected an integer{'' if minimum is None else f' >= {minimum}'}, got {value!r}")
    if minimum is not None and value < minimum:
        fail(where, f"expected an integer >= {minimum}, got {value}")
    return value


def _bool(value: Any, where: str, fail: _Fail) -> bool:
    if not isinstance(value, bool):
        fail(where, f"expected true or false, got {value!r}")
    return value


def _num(value: Any, where: str, fail: _Fail, *, optional: bool = False) -> float | None:
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
        fail(where, f"expected a positive number, got {value!r}")
    return float(value)


def _str(value: Any, where: str, fail: _Fail, *, choices: tuple[str, ...] | None = None,
         optional: bool = False) -> str | None:
    if value is None and optional:
        return None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = str(value)  # e.g. metric_config: 2024 written without quotes
    if not isinstance(value, str) or not value:
        fail(where, f"expected a non-empty string, got {value!r}")
    if choices is not None and value not in choices:
        fail(where, f"expected one of {list(choices)}, got {value!r}")
    return value


def _section(raw: Any, name: str, fail: _Fail) -> dict[str, Any]:
    cls = _SECTIONS[name]
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        fail(name, f"expected a mapping, got {type(raw).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    for key in raw:
        if key not in known:
            fail(f"{name}.{key}", f"unknown field; {name} takes {sorted(known)}")
    return dict(raw)


def _metric_list(value: Any, where: str, fail: _Fail) -> tuple[str, ...]:
    if not isinstance(value, list) or not value:
        fail(where, "expected a non-empty list of metric names")
    for i, m in enumerate(value):
        if m not in KNOWN_METRICS:
            fail(f"{where}[{i}]", f"unknown metric {m!r}; known: {list(KNOWN_METRICS)}")
    return tuple(value)


def _validate_grid(raw: Any, fail: _Fail) -> dict[str, tuple[Any, ...]]:
    if not isinstance(raw, dict) or not raw:
        fail("grid", "expected a non-empty mapping of axis -> list of values, e.g. {eval.n_map: [64, 128]}")
    grid: dict[str, tuple[Any, ...]] = {}
    for axis, values in raw.items():
        where = f"grid.{axis}"
        stage, _, name = str(axis).partition(".")
        if stage not in AXIS_STAGES or not name:
            fail(where, "an axis is written 'train.<NivaConfig field>', 'train.data_ratio' or "
                        f"'eval.<{'|'.join(EVAL_AXES)}>'")
        if stage == "eval" and name not in EVAL_AXES:
            fail(where, f"the evaluation stage varies only {list(EVAL_AXES)} at run time")
        if not isinstance(values, list) or not values:
            fail(where, "expected a non-empty list of values")
        if len(set(map(repr, values))) != len(values):
            fail(where, f"duplicate values in {values}")
        for i, v in enumerate(values):
            if isinstance(v, (dict, list)) or v is None:
                fail(f"{where}[{i}]", f"expected a scalar, got {v!r}")
            if name == "data_ratio" and (isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 1):
                fail(f"{where}[{i}]", f"a data ratio is a fraction in (0, 1], got {v!r}")
            if name in EVAL_AXES:
                _int(v, f"{where}[{i}]", fail, minimum=1)
        grid[str(axis)] = tuple(values)
    return grid


def build_spec(raw: dict[str, Any], *, profile: str, source: str) -> AblationSpec:
    """Validate a parsed spec (profile not yet applied) and resolve it for ``profile``."""
    fail = _Fail(source)
    if not isinstance(raw, dict):
        fail("<top>", "a spec is a YAML mapping")
    for key in raw:
        if key not in _TOP_LEVEL:
            fail(str(key), f"unknown top-level field; a spec takes {sorted(_TOP_LEVEL)}")
    profiles = raw.get("profiles") or {}
    if not isinstance(profiles, dict):
        fail("profiles", "expected a mapping of profile name -> overrides")
    if profile not in profiles:
        fail("profiles", f"no profile {profile!r}; this spec defines {sorted(profiles) or 'none'}")
    override = profiles[profile] or {}
    if not isinstance(override, dict):
        fail(f"profiles.{profile}", "expected a mapping of overrides")
    for key in override:
        if key not in _TOP_LEVEL - {"profiles", "name"}:
            fail(f"profiles.{profile}.{key}", "a profile may override grid, seeds, data, train, eval, report, title")
    merged = deep_merge({k: v for k, v in raw.items() if k != "profiles"}, override)
    merged = _expand_env(merged, "", fail)

    name = _str(merged.get("name"), "name", fail)
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        fail("name", f"use letters, digits, '_', '-', '.' only (it names the output folder), got {name!r}")
    grid = _validate_grid(merged.get("grid"), fail)

    seeds_raw = merged.get("seeds", [0])
    if not isinstance(seeds_raw, list) or not seeds_raw:
        fail("seeds", f"expected a non-empty list of integers, got {seeds_raw!r}")
    seeds = tuple(_int(s, f"seeds[{i}]", fail, minimum=0) for i, s in enumerate(seeds_raw))
    if len(set(seeds)) != len(seeds):
        fail("seeds", f"duplicate seeds in {list(seeds)}")

    d = _section(merged.get("data"), "data", fail)
    data = DataSpec(
        source=_str(d.get("source", "synth"), "data.source", fail, choices=DATA_SOURCES),
        synth_dir=_str(d.get("synth_dir", DataSpec.synth_dir), "data.synth_dir", fail),
        synth_profile=_str(d.get("synth_profile", DataSpec.synth_profile), "data.synth_profile", fail),
        synth_seed=_int(d.get("synth_seed", 0), "data.synth_seed", fail, minimum=0),
        womd_dir=_str(d.get("womd_dir"), "data.womd_dir", fail, optional=True),
        train_split=_str(d.get("train_split", "training"), "data.train_split", fail),
        val_split=_str(d.get("val_split", "validation"), "data.val_split", fail),
        cache_dir=_str(d.get("cache_dir"), "data.cache_dir", fail, optional=True),
        max_val_scenarios=_int(d.get("max_val_scenarios"), "data.max_val_scenarios", fail, minimum=1,
                               optional=True),
        workers=_int(d.get("workers", 2), "data.workers", fail, minimum=1),
    )
    if data.source == "womd" and not data.womd_dir:
        fail("data.womd_dir", "data.source is 'womd' but no womd_dir is given (e.g. womd_dir: ${WOMD})")

    t = _section(merged.get("train"), "train", fail)
    config = t.get("config") or {}
    if not isinstance(config, dict):
        fail("train.config", "expected a mapping of NivaConfig field -> value")
    train = TrainSpec(
        profile=_str(t.get("profile", "cpu"), "train.profile", fail),
        config=dict(config),
        max_steps=_int(t.get("max_steps"), "train.max_steps", fail, minimum=1, optional=True),
        epochs=_num(t.get("epochs"), "train.epochs", fail, optional=True),
        batch_size=_int(t.get("batch_size"), "train.batch_size", fail, minimum=1, optional=True),
        device=_str(t.get("device", "auto"), "train.device", fail, choices=DEVICES),
        launcher=_str(t.get("launcher"), "train.launcher", fail, optional=True),
        tensorboard=_bool(t.get("tensorboard", True), "train.tensorboard", fail),
        torch_threads=_int(t.get("torch_threads"), "train.torch_threads", fail, minimum=1, optional=True),
        isolate=_bool(t.get("isolate", True), "train.isolate", fail),
    )
    for axis in grid:
        if axis.startswith("train.") and axis[len("train."):] in config:
            fail(f"train.config.{axis[len('train.'):]}", f"is swept by grid.{axis}; set it in one place only")

    e = _section(merged.get("eval"), "eval", fail)
    evaluation = EvalSpec(
        rollouts=_int(e.get("rollouts", 32), "eval.rollouts", fail, minimum=1),
        metric_config=_str(e.get("metric_config", "2024"), "eval.metric_config", fail),
        engine=_str(e.get("engine", "auto"), "eval.engine", fail, choices=ENGINES),
        device=_str(e.get("device", "auto"), "eval.device", fail, choices=DEVICES),
        workers=_int(e.get("workers", 1), "eval.workers", fail, minimum=1),
        batch_size=_int(e.get("batch_size", 8), "eval.batch_size", fail, minimum=1),
        warmup_scenarios=_int(e.get("warmup_scenarios", 1), "eval.warmup_scenarios", fail, minimum=0),
        torch_threads=_int(e.get("torch_threads"), "eval.torch_threads", fail, minimum=1, optional=True),
    )

    r = _section(merged.get("report"), "report", fail)
    metrics = _metric_list(r.get("metrics", list(ReportSpec.metrics)), "report.metrics", fail)
    published = _str(r.get("published"), "report.published", fail, optional=True)
    if published is not None:
        from niva.wosac import published as published_module

        if published not in published_module.ABLATIONS:
            fail("report.published", f"no published table {published!r}; known: {sorted(published_module.ABLATIONS)}")
    published_keys = r.get("published_keys") or {}
    if not isinstance(published_keys, dict) or any(k not in grid for k in published_keys):
        fail("report.published_keys", f"expected a mapping from grid axes {list(grid)} to published keys")
    plot_x = _str(r.get("plot_x", next(iter(grid))), "report.plot_x", fail)
    if plot_x not in grid:
        fail("report.plot_x", f"must be one of the grid axes {list(grid)}, got {plot_x!r}")
    plot_series = _str(r.get("plot_series"), "report.plot_series", fail, optional=True)
    if plot_series is not None and (plot_series not in grid or plot_series == plot_x):
        fail("report.plot_series", f"must be a grid axis other than plot_x ({list(grid)}), got {plot_series!r}")
    plot_metrics = _metric_list(r.get("plot_metrics", list(metrics)), "report.plot_metrics", fail)
    report = ReportSpec(
        metrics=metrics,
        published=published,
        published_keys={str(k): str(v) for k, v in published_keys.items()},
        plot_x=plot_x,
        plot_series=plot_series,
        plot_metrics=plot_metrics,
        caption=str(r.get("caption", "")),
    )
    return AblationSpec(
        name=name,
        title=str(merged.get("title") or name),
        description=str(merged.get("description") or ""),
        grid=grid,
        seeds=seeds,
        data=data,
        train=train,
        eval=evaluation,
        report=report,
        profile=profile,
        source=source,
    )


def load_spec(path: str | os.PathLike, *, profile: str = "quick", seeds: list[int] | None = None) -> AblationSpec:
    """Read, merge the profile, validate. ``seeds`` (from ``--seeds``) replaces the spec's seeds."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"{path}: no such spec file (the jobs live in bench/ablations/*.yaml)")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise SpecError(f"{path}: not valid YAML: {exc}") from exc
    if seeds is not None:
        raw = dict(raw or {})
        raw["profiles"] = {k: {**(v or {}), "seeds": list(seeds)} for k, v in (raw.get("profiles") or {}).items()}
    return build_spec(raw, profile=profile, source=str(path))
