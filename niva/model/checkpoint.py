"""Reading a checkpoint file safely, and the model it holds: every way a ``.pt`` file can be wrong becomes one line.

``torch.load`` reports a text file as a 29-line ``UnpicklingError``, a truncated file as a zip error deep in its
reader, and loads a file whose compressed member is damaged without noticing (it never checks the zip CRCs).
:func:`read_state` checks the container first (a zip archive, complete, every member's CRC intact), then
unpickles, then checks that it is a NIVA checkpoint, so the user learns *what* is wrong with the file;
:func:`load_checkpoint` builds the model from it (what every policy, benchmark and command that runs a trained
NIVA calls). Training writes the files (``niva.model.train.save_checkpoint``).
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import Any

import torch

from niva.errors import NivaError
from niva.model.config import NivaConfig
from niva.model.niva import Niva

RETRAIN_HINT = "retrain it (`make train` or `niva train`) or copy it again"


class CheckpointError(ValueError, NivaError):
    """A checkpoint file that cannot be used: not a checkpoint, truncated, damaged, or of another model version."""


class CheckpointMissing(FileNotFoundError, NivaError):
    """No checkpoint file at the path (a ``FileNotFoundError``, so callers that catch those still do)."""


def read_state(path: str | os.PathLike, map_location: str | torch.device = "cpu",
               required: tuple[str, ...] = ("model", "config")) -> dict[str, Any]:
    """The dict saved by ``torch.save`` at ``path``, after checking the file is whole and holds ``required``."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointMissing(f"{path}: no NIVA checkpoint there (train one with `make train` or `niva train`)")
    size = path.stat().st_size
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as f:
            head = f.read(64)
        if head.startswith(b"PK\x03\x04"):  # a zip that lost its end (the central directory)
            raise CheckpointError(f"{path}: truncated or corrupt file ({size} bytes, the zip archive has no end): "
                                  f"{RETRAIN_HINT}")
        looks = "a text file" if head and all(32 <= b < 127 or b in (9, 10, 13) for b in head) else "not a zip"
        raise CheckpointError(f"{path}: not a PyTorch checkpoint ({looks}, {size} bytes; expected the .pt that "
                              f"`niva train` writes): {RETRAIN_HINT}")
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise CheckpointError(f"{path}: truncated or corrupt file ({size} bytes; {exc}): {RETRAIN_HINT}") from exc
    if bad is not None:
        raise CheckpointError(f"{path}: damaged member {bad!r} (CRC mismatch): the file is corrupt; {RETRAIN_HINT}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means the same thing to the user
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path}: cannot be read as a checkpoint ({first}): {RETRAIN_HINT}") from exc
    if not isinstance(state, dict) or any(k not in state for k in required):
        have = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{path}: not a NIVA checkpoint (needs {list(required)}, holds {have}): "
                              f"{RETRAIN_HINT}")
    return state


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> tuple[Niva, NivaConfig]:
    """``(model in eval mode, config)`` from a checkpoint written by training."""
    path = Path(path)
    state = read_state(path, map_location)
    cfg = NivaConfig.from_dict(state["config"])
    model = Niva(cfg)
    try:
        missing, unexpected = model.load_state_dict(state["model"], strict=False)
    except RuntimeError as exc:  # a tensor of another shape: a checkpoint of an older/newer model version
        first = str(exc).strip().splitlines()
        raise CheckpointError(f"NIVA checkpoint {path} does not fit the current model code "
                              f"({' '.join(line.strip() for line in first[:2])}); retrain it (`make train`)") from exc
    # checkpoints from before the prior's action skip existed: a zero skip is exactly the old model
    if unexpected or set(missing) - {"action_skip.weight"}:
        raise CheckpointError(f"{path}: not a checkpoint of this NIVA (missing {missing}, unexpected {unexpected}); "
                              "retrain it (`make train`)")
    return model.to(map_location).eval(), cfg
