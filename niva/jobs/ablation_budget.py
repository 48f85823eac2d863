"""What a data-ratio cell keeps equal to the full-data model: the number of epochs or the number of steps.

Why it must be said: "train on 10 % of the data" is two different experiments. The paper trains every subset for
the same 20 epochs, so a smaller subset also gets fewer optimiser steps (``epochs``, the default); the other
reading gives every subset the full model's optimiser budget, so a small subset is passed over many more times
(``steps``). A config is either step-based (``max_steps > 0``, the CPU profile) or epoch-based (``max_steps = 0``,
the paper profile: the trainer computes ``epochs x steps per epoch`` from the subset it trains on). Each mode is
native to one kind and translated for the other:

- ``epochs`` + step-based: every step count of the schedule is scaled by the ratio (``max_steps``, ``warmup_steps``,
  ``finetune_steps``; and ``eval_every`` / ``checkpoint_every``, so each cell's validation curve has as many points
  and the plateau rule's window covers the same share of training), each at least 1.
- ``steps`` + epoch-based: ``epochs`` is divided by the ratio (rounded), so ``epochs x steps per epoch`` of the
  subset is the full set's step count.
- ``epochs`` + epoch-based and ``steps`` + step-based: the config as it is.

A ratio of 1 never changes the config, so the full-data cell stays the default model (and its cache entry).
"""

from __future__ import annotations

from typing import Any

STEP_FIELDS = ("max_steps", "warmup_steps", "finetune_steps", "eval_every", "checkpoint_every")


def budget_overrides(config: Any, ratio: float, mode: str) -> dict[str, Any]:
    """The ``NivaConfig`` fields to replace for a cell trained on ``ratio`` of the data under ``mode``."""
    if mode not in ("epochs", "steps"):
        raise ValueError(f"ratio budget must be 'epochs' or 'steps', got {mode!r}")
    if ratio >= 1.0:
        return {}
    step_based = config.max_steps > 0
    if mode == "epochs" and step_based:
        return {name: max(1, int(round(getattr(config, name) * ratio))) for name in STEP_FIELDS
                if getattr(config, name) > 0}
    if mode == "steps" and not step_based:
        return {"epochs": max(1, int(round(config.epochs / ratio)))}
    return {}


def scale_budget(config: Any, ratio: float, mode: str) -> Any:
    """``config`` with :func:`budget_overrides` applied (the same object when nothing changes)."""
    changes = budget_overrides(config, ratio, mode)
    return config.replace(**changes) if changes else config
