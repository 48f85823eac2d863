"""``niva model-info`` as a function: NIVA's parameter count per module and in total, for a config or a checkpoint."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from niva.model.config import NivaConfig


@dataclass(frozen=True)
class ModelInfo:
    config: "NivaConfig"
    counts: dict[str, int]  # parameters per top-level module
    total: int


def model_info(*, profile: str = "paper", config: str | os.PathLike | None = None,
               checkpoint: str | os.PathLike | None = None) -> ModelInfo:
    """The counts of the model ``checkpoint`` holds, else of a fresh model of ``profile`` + the YAML ``config``."""
    from niva.model.config import NivaConfig
    from niva.model.niva import Niva

    if checkpoint:
        from niva.model.checkpoint import load_checkpoint

        model, cfg = load_checkpoint(checkpoint)
    else:
        cfg = NivaConfig.from_overrides(profile, config_file=config or None)
        model = Niva(cfg)
    return ModelInfo(config=cfg, counts=model.parameter_counts(), total=model.num_parameters())
