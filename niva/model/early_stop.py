"""When the teacher-forced stage has converged: a validation-NLL plateau rule, as pure functions of the history.

Why a rule of its own: "trained to convergence" must be a stated, checkable criterion, not a number of steps
someone liked. The rule reads the validation history the trainer already records (``{"step", "val_nll", ...}``
per evaluation, ``niva.model.train``): the teacher-forced stage ends at the first evaluation where the best
validation NLL so far improved by less than ``min_delta`` nats per agent-step over the best one ``evals``
evaluations earlier, or at the schedule's own end (the max-steps cap), whichever comes first. Closed-loop
fine-tuning (``finetune_steps``) follows either way. Because the verdict is a function of the history alone, a
resumed run re-derives it, and an existing checkpoint can be checked against it (``niva.jobs.ablation_models``
does that for the shipped default). No torch here: the spec module imports it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class PlateauRule:
    """Stop when ``best(history up to now) > best(history up to ``evals`` evaluations ago) - min_delta``."""

    min_delta: float  # nats per agent-step
    evals: int  # the window, in validation evaluations (eval_every steps each)
    metric: str = "val_nll"

    def __post_init__(self) -> None:
        if not self.min_delta > 0 or self.evals < 1:
            raise ValueError(f"a plateau rule needs min_delta > 0 and evals >= 1, got {self.min_delta}, {self.evals}")

    def describe(self) -> str:
        return (f"validation NLL improved by less than {self.min_delta:g} nats/agent-step over the last "
                f"{self.evals} evaluations")


def _entries(history: Sequence[Mapping[str, Any]], metric: str, planned: int) -> list[tuple[int, float]]:
    """(step, value) of the teacher-forced stage's evaluations, in step order, one per step (a resumed run may
    record the step it resumed at twice; the last record wins)."""
    by_step: dict[int, float] = {}
    for entry in history:
        step, value = entry.get("step"), entry.get(metric)
        if isinstance(step, (int, float)) and step <= planned and isinstance(value, (int, float)) \
                and math.isfinite(value):
            by_step[int(step)] = float(value)
    return sorted(by_step.items())


def plateau_step(history: Sequence[Mapping[str, Any]], rule: PlateauRule, planned: int) -> int | None:
    """The first evaluation step (at most ``planned``, the schedule's end) at which ``rule`` fires, else None."""
    best = math.inf
    bests: list[float] = []
    for i, (step, value) in enumerate(_entries(history, rule.metric, planned)):
        best = min(best, value)
        bests.append(best)
        if i >= rule.evals and bests[i - rule.evals] - best < rule.min_delta:
            return step
    return None


def pretrain_end(history: Sequence[Mapping[str, Any]], rule: PlateauRule, planned: int) -> int:
    """Where the teacher-forced stage ends: the plateau step, or ``planned`` (the cap) when the rule has not fired.
    Idempotent: ``pretrain_end(h, r, pretrain_end(h, r, p)) == pretrain_end(h, r, p)``."""
    step = plateau_step(history, rule, planned)
    return planned if step is None else min(planned, step)


def stop_reason(history: Sequence[Mapping[str, Any]], rule: PlateauRule | None, planned: int) -> dict[str, Any]:
    """What a training record says about its teacher-forced stage: ``{"reason": "plateau" | "cap" | "no rule",
    "pretrain_steps": ..., "rule": ...}``."""
    if rule is None:
        return {"reason": "no rule", "pretrain_steps": planned, "rule": None}
    step = plateau_step(history, rule, planned)
    return {"reason": "cap" if step is None else "plateau", "pretrain_steps": planned if step is None else step,
            "rule": rule.describe()}
