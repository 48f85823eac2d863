"""The ablation job spec: one YAML file under ``bench/ablations/`` -> one validated, frozen ``AblationSpec``.

Why a spec file and not flags: an ablation is only worth something if someone else can rerun it and get the same
table, so everything that decides the numbers (grid, data, training budget, rollouts, metric config, engine,
seeds) lives in one reviewed file, and its hash goes into the provenance of every result. A spec holds a
``profiles`` mapping (``quick``, ``paper``, ...) of overrides that are deep-merged over the base before
validation, so the two profiles cannot drift apart in anything they do not deliberately change.

The sections (``data``, ``train``, ``eval``, ``report``) are checked by one generic :func:`from_mapping` against
their dataclasses: the fields' names, types and defaults, plus the bounds a type cannot say (``minimum``,
``choices``, ``positive``) in the field's metadata. Only checks across fields are written out in
:func:`build_spec`. Errors name the file and the dotted field (``bench/ablations/blocks.yaml: train.max_steps:
expected an integer >= 1, got 'ten'``), because a typo in a spec should cost seconds, not a failed overnight job.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import yaml

from niva.errors import NivaError
from niva.jobs.ablation_stats import DIRECTION
from niva.model.early_stop import PlateauRule
from niva.wosac.aggregate import BUCKET_NAMES

# Axis prefix -> which stage the value goes to. train.* axes change the trained model (one model per value);
# eval.* axes change only the evaluation of a model (the neighbourhood ablation: one model, many evaluations).
AXIS_STAGES = ("train", "eval")
# eval.* axes the evaluation stage understands (run-time arguments of the NIVA policy).
EVAL_AXES = ("n_map", "n_agent")
ENGINES = ("fast", "official", "auto")
DATA_SOURCES = ("synth", "womd")
DEVICES = ("auto", "cpu", "cuda")

# Metric columns a table or plot may name: the aggregator's bucket names (the official SimAgentsBucketedMetrics
# fields) plus the figures the ablation job measures itself.
JOB_METRICS = (
    "ms_per_scenario",
    "cpu_ms_per_scenario",
    "num_parameters",
    "peak_train_memory_mb",
    "probe_peak_rss_mb",  # the memory probe (train.memory_probe_steps): CPU peak-RSS rise of a training batch
    "probe_peak_gpu_mb",  # the same batches on the GPU (torch.cuda.max_memory_allocated), where one is present
    "train_wall_s",
)
RATIO_BUDGETS = ("epochs", "steps")
KNOWN_METRICS = BUCKET_NAMES + JOB_METRICS

T = TypeVar("T")


class SpecError(ValueError, NivaError):
    """A job spec is missing, does not parse, or has an invalid field (the message names file and field)."""


def _checked(default: Any, **bounds: Any) -> Any:
    """A field with bounds for :func:`from_mapping`: ``minimum`` (integers), ``choices`` (strings), ``positive``
    (numbers)."""
    return field(default=default, metadata=bounds)


@dataclass(frozen=True)
class DataSpec:
    """Where the scenarios come from. ``synth``: generated on first use into ``synth_dir``; ``womd``: a real
    download laid out as Waymo ships it (``womd_dir/training``, ``womd_dir/validation``)."""

    source: str = _checked("synth", choices=DATA_SOURCES)
    synth_dir: str = "data/synth"
    synth_profile: str = "default"
    synth_seed: int = _checked(0, minimum=0)
    womd_dir: str | None = None
    train_split: str = "training"
    val_split: str = "validation"
    cache_dir: str | None = None  # the preprocessed training cache (default: data/cache/<name of the data dir>)
    max_val_scenarios: int | None = _checked(None, minimum=1)
    workers: int = _checked(2, minimum=1)  # processes for generating and preprocessing


@dataclass(frozen=True)
class TrainSpec:
    """How each model is trained. ``config`` overrides ``NivaConfig`` fields; ``profile`` names the trainer's own
    profile (``cpu``, ``paper``); ``launcher`` documents the multi-GPU command of the paper profile."""

    profile: str = "cpu"
    config: dict[str, Any] = field(default_factory=dict)
    max_steps: int | None = _checked(None, minimum=1)
    epochs: float | None = _checked(None, positive=True)
    batch_size: int | None = _checked(None, minimum=1)
    device: str = _checked("auto", choices=DEVICES)
    launcher: str | None = None
    tensorboard: bool = True
    torch_threads: int | None = _checked(None, minimum=1)  # torch.set_num_threads for training (None: default)
    isolate: bool = True  # train each model in a fresh process: a clean memory baseline, and a crash is contained
    # The validation NLL during training (on the validation split's cache, NivaConfig.eval_scenarios of it): the
    # curve each cell keeps, and what the plateau rule reads.
    validate: bool = False
    # The convergence criterion (niva.model.early_stop.PlateauRule): the teacher-forced stage ends once the best
    # validation NLL improved by less than plateau_min_delta nats over the last plateau_evals evaluations, or at
    # the schedule's max steps (the cap), whichever comes first. Both or neither; needs validate.
    plateau_min_delta: float | None = _checked(None, positive=True)
    plateau_evals: int | None = _checked(None, minimum=1)
    # What a data ratio < 1 keeps equal: "epochs" (the paper's setup: a smaller subset gets proportionally fewer
    # steps) or "steps" (every ratio the same optimiser budget). See niva.jobs.ablation_budget.
    ratio_budget: str = _checked("epochs", choices=RATIO_BUDGETS)
    # A committed checkpoint (a path relative to the repository, e.g. models/niva_cpu_ablation.pt) used for a cell
    # whose model equals it (same config fingerprint, data, ratio, device, and a plateau rule that would not have
    # stopped it earlier) instead of training it again: niva.jobs.ablation_models.reused_model. None: train all.
    reuse_checkpoint: str | None = None
    # Measure each model's training memory on a fixed set of batches (this many teacher-forced and as many
    # fine-tuning steps, in a fresh process): CPU peak RSS, and GPU memory where a GPU is present.
    memory_probe_steps: int | None = _checked(None, minimum=1)

    def plateau_rule(self) -> PlateauRule | None:
        if self.plateau_min_delta is None or self.plateau_evals is None:
            return None
        return PlateauRule(min_delta=self.plateau_min_delta, evals=self.plateau_evals)


@dataclass(frozen=True)
class EvalSpec:
    """How each cell is evaluated: closed-loop rollouts of the trained NIVA policy, scored with a metric config.
    ``workers``: scoring processes (official engine); ``batch_size``: scenarios simulated together."""

    rollouts: int = _checked(32, minimum=1)
    metric_config: str = "2024"
    engine: str = _checked("auto", choices=ENGINES)
    device: str = _checked("auto", choices=DEVICES)
    workers: int = _checked(1, minimum=1)
    batch_size: int = _checked(8, minimum=1)
    warmup_scenarios: int = _checked(1, minimum=0)
    torch_threads: int | None = _checked(None, minimum=1)  # torch.set_num_threads while rolling out


@dataclass(frozen=True)
class ReportSpec:
    """What the table and plot show. ``published`` names a table of ``niva.wosac.published``;
    ``published_keys`` maps our grid axes to that table's keys where the names differ."""

    metrics: tuple[str, ...] = ("realism_meta_metric", "min_ade")
    published: str | None = None
    published_keys: dict[str, str] = field(default_factory=dict)
    plot_x: str | None = None  # resolved by build_spec: the first grid axis
    plot_series: str | None = None
    plot_metrics: tuple[str, ...] = ()  # resolved by build_spec: the table's metrics
    caption: str = ""
    # The row every other row is compared with (paired difference, verdict): {axis: value} for every grid axis;
    # resolved by build_spec (default: the first grid point).
    reference: dict[str, Any] = field(default_factory=dict)
    # The metrics that get a paired difference and a verdict column (default: realism and minADE, where shown).
    compare: tuple[str, ...] = ()
    bootstrap: int = _checked(2000, minimum=100)  # bootstrap replicates per interval (seeded: same table every run)


@dataclass(frozen=True)
class ScheduleSpec:
    """How the cells run on this machine: ``slots`` trainings / evaluations side by side, each in its own process
    (one per core on the 2-core box); 1 = one after the other, in plan order."""

    slots: int = _checked(1, minimum=1)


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
    schedule: ScheduleSpec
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


_SPEC_TYPES = typing.get_type_hints(AblationSpec)
_SECTIONS: dict[str, type] = {name: t for name, t in _SPEC_TYPES.items() if dataclasses.is_dataclass(t)}
# The YAML's top-level keys: the spec's fields but the two load_spec sets itself, plus the profiles.
_TOP_LEVEL = (set(_SPEC_TYPES) - {"profile", "source"}) | {"profiles"}
_PROFILE_OVERRIDES = _TOP_LEVEL - {"profiles", "name"}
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


def _int(value: Any, where: str, fail: _Fail, *, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or (minimum is not None and value < minimum):
        fail(where, f"expected an integer{'' if minimum is None else f' >= {minimum}'}, got {value!r}")
    return value


def _bool(value: Any, where: str, fail: _Fail) -> bool:
    if not isinstance(value, bool):
        fail(where, f"expected true or false, got {value!r}")
    return value


def _num(value: Any, where: str, fail: _Fail, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (positive and value <= 0):
        fail(where, f"expected a {'positive ' if positive else ''}number, got {value!r}")
    return float(value)


def _str(value: Any, where: str, fail: _Fail, *, choices: tuple[str, ...] | None = None,
         allow_empty: bool = False) -> str:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = str(value)  # e.g. metric_config: 2024 written without quotes
    if not isinstance(value, str) or not (value or allow_empty):
        fail(where, f"expected a {'' if allow_empty else 'non-empty '}string, got {value!r}")
    if choices is not None and value not in choices:
        fail(where, f"expected one of {list(choices)}, got {value!r}")
    return value


def _scalar(value: Any, kind: Any, where: str, fail: _Fail, **bounds: Any) -> Any:
    if kind is Any:
        return value
    if kind is bool:
        return _bool(value, where, fail)
    if kind is int:
        return _int(value, where, fail, **bounds)
    if kind is float:
        return _num(value, where, fail, **bounds)
    if kind is str:
        return _str(value, where, fail, **bounds)
    raise TypeError(f"{where}: a spec field of type {kind} has no check")


def _field_value(value: Any, kind: Any, spec_field: dataclasses.Field, where: str, fail: _Fail) -> Any:
    """``value`` checked against the field's type (optional, mapping, list or scalar) and its bounds."""
    args = typing.get_args(kind)
    if typing.get_origin(kind) in (typing.Union, types.UnionType):  # ``X | None``: None is allowed
        if value is None:
            return None
        (kind,) = [a for a in args if a is not type(None)]
        args = typing.get_args(kind)
    origin = typing.get_origin(kind)
    if origin is dict:
        if value is None:  # an empty YAML mapping (``config:`` with nothing under it)
            return {}
        if not isinstance(value, dict):
            fail(where, f"expected a mapping, got {type(value).__name__}")
        key_kind, value_kind = args
        return {_scalar(k, key_kind, where, fail): _scalar(v, value_kind, f"{where}.{k}", fail)
                for k, v in value.items()}
    if origin is tuple:
        if not isinstance(value, list) or not value:
            fail(where, f"expected a non-empty list, got {value!r}")
        return tuple(_scalar(v, args[0], f"{where}[{i}]", fail) for i, v in enumerate(value))
    bounds = dict(spec_field.metadata)
    if kind is str:
        bounds["allow_empty"] = spec_field.default == ""  # a field that defaults to "" may be left empty
    return _scalar(value, kind, where, fail, **bounds)


def from_mapping(cls: type[T], raw: Any, where: str, fail: _Fail) -> T:
    """A YAML mapping (None: all defaults) -> the frozen dataclass ``cls``. Unknown keys are errors; every given
    value is checked against its field's type and metadata bounds; absent keys take the dataclass's defaults."""
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        fail(where, f"expected a mapping, got {type(raw).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in raw:
        if key not in fields:
            fail(f"{where}.{key}", f"unknown field; {where} takes {sorted(fields)}")
    kinds = typing.get_type_hints(cls)
    return cls(**{name: _field_value(raw[name], kinds[name], f, f"{where}.{name}", fail)
                  for name, f in fields.items() if name in raw})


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


def _resolve_report(report: ReportSpec, grid: dict[str, tuple[Any, ...]], fail: _Fail) -> ReportSpec:
    """Metric names, the published table, and the axes the plot uses; the plot's defaults filled in."""
    from niva.wosac import published as published_module

    for name in ("metrics", "plot_metrics"):
        for i, metric in enumerate(getattr(report, name)):
            if metric not in KNOWN_METRICS:
                fail(f"report.{name}[{i}]", f"unknown metric {metric!r}; known: {list(KNOWN_METRICS)}")
    if report.published is not None and report.published not in published_module.ABLATIONS:
        fail("report.published",
             f"no published table {report.published!r}; known: {sorted(published_module.ABLATIONS)}")
    if any(k not in grid for k in report.published_keys):
        fail("report.published_keys", f"expected a mapping from grid axes {list(grid)} to published keys")
    plot_x = report.plot_x or next(iter(grid))
    if plot_x not in grid:
        fail("report.plot_x", f"must be one of the grid axes {list(grid)}, got {plot_x!r}")
    if report.plot_series is not None and (report.plot_series not in grid or report.plot_series == plot_x):
        fail("report.plot_series",
             f"must be a grid axis other than plot_x ({list(grid)}), got {report.plot_series!r}")
    reference = dict(report.reference) or {axis: values[0] for axis, values in grid.items()}
    if set(reference) != set(grid):
        fail("report.reference", f"names one value for every grid axis {list(grid)}, got {sorted(reference)}")
    for axis, value in list(reference.items()):
        matches = [v for v in grid[axis] if v == value]
        if not matches:
            fail(f"report.reference.{axis}", f"{value!r} is not one of the grid's values {list(grid[axis])}")
        reference[axis] = matches[0]  # the grid's own spelling (1 -> 1.0), as the rows carry it
    compare = report.compare or tuple(m for m in ("realism_meta_metric", "min_ade") if m in report.metrics)
    for i, metric in enumerate(compare):
        if metric not in report.metrics or metric not in DIRECTION:
            fail(f"report.compare[{i}]", f"{metric!r} must be one of report.metrics with a better direction "
                                         f"({[m for m in report.metrics if m in DIRECTION]})")
    return dataclasses.replace(report, plot_x=plot_x, plot_metrics=report.plot_metrics or report.metrics,
                               reference={axis: reference[axis] for axis in grid}, compare=tuple(compare))


def _check_train(train: TrainSpec, fail: _Fail) -> None:
    """The training options that only make sense together."""
    if (train.plateau_min_delta is None) != (train.plateau_evals is None):
        fail("train.plateau_evals" if train.plateau_evals is None else "train.plateau_min_delta",
             "the plateau rule needs both plateau_min_delta and plateau_evals")
    if train.plateau_rule() is not None and not train.validate:
        fail("train.validate", "the plateau rule reads the validation NLL: set validate: true")
    if train.launcher and (train.validate or train.memory_probe_steps):
        fail("train.launcher", "validate and memory_probe_steps run with the in-process trainer only; "
                               "leave them out of a launcher profile")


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
        if key not in _PROFILE_OVERRIDES:
            fail(f"profiles.{profile}.{key}", f"a profile may override {', '.join(sorted(_PROFILE_OVERRIDES))}")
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

    sections = {key: from_mapping(cls, merged.get(key), key, fail) for key, cls in _SECTIONS.items()}
    data, train = sections["data"], sections["train"]
    if data.source == "womd" and not data.womd_dir:
        fail("data.womd_dir", "data.source is 'womd' but no womd_dir is given (e.g. womd_dir: ${WOMD})")
    for axis in grid:
        if axis.startswith("train.") and axis[len("train."):] in train.config:
            fail(f"train.config.{axis[len('train.'):]}", f"is swept by grid.{axis}; set it in one place only")
    _check_train(train, fail)
    sections["report"] = _resolve_report(sections["report"], grid, fail)
    return AblationSpec(
        name=name,
        title=str(merged.get("title") or name),
        description=str(merged.get("description") or ""),
        grid=grid,
        seeds=seeds,
        profile=profile,
        source=source,
        **sections,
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
