"""The records an ablation job passes between its runner and its stages: a cell, the data set, a trained model.

Why a module of their own: both the runner (``niva.jobs.ablation``) and the stages (``niva.jobs.ablation_stages``)
use them, so they sit below both and the imports run one way (spec/types <- stages <- runner <- command).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


def format_axis_value(value: Any) -> str:
    """An axis value as it appears in cell and model keys: ``0.5``, ``1``, ``64`` (floats without trailing zeros)."""
    return format(value, "g") if isinstance(value, float) else str(value)


@dataclass(frozen=True)
class Cell:
    """One grid point x one seed. ``params`` maps the spec's axes (``train.n_blocks``, ``eval.n_map``) to values."""

    params: tuple[tuple[str, Any], ...]
    seed: int

    @property
    def key(self) -> str:
        """File-name-safe, human-readable and stable: ``n_map=64__n_agent=2__seed=0``."""
        parts = [f"{axis.split('.', 1)[1]}={format_axis_value(value)}" for axis, value in self.params]
        return "__".join(parts + [f"seed={self.seed}"])

    def values(self, stage: str) -> dict[str, Any]:
        """The axis values of one stage, without the prefix: ``{"n_map": 64}``."""
        prefix = f"{stage}."
        return {a[len(prefix):]: v for a, v in self.params if a.startswith(prefix)}

    def as_dict(self) -> dict[str, Any]:
        return {axis: value for axis, value in self.params}


@dataclass(frozen=True)
class DataSet:
    """The scenario files of a job. ``manifest`` goes verbatim into provenance.json."""

    train_paths: tuple[str, ...]
    val_paths: tuple[str, ...]
    manifest: dict[str, Any] = field(default_factory=dict)
    train_cache: str | None = None  # the preprocessed training cache the trainer reads
    val_cache: str | None = None  # the validation split's cache, for the validation NLL during training


@dataclass(frozen=True)
class TrainedModel:
    """A trained checkpoint and what training it cost, as measured by the training stage."""

    checkpoint: str
    num_parameters: int
    peak_train_memory_mb: float | None
    memory_measure: str  # how peak memory was measured (e.g. "torch.cuda.max_memory_allocated")
    train_wall_s: float
    info: dict[str, Any] = field(default_factory=dict)  # steps, throughput, number of training scenarios, ...
    status: str = "ok"  # "ok" | "out_of_memory"
