"""The CLI's error convention: a known error is one line on stderr and exit 2; ``--debug`` gives the traceback.

Covers the checkpoint file checks (``niva.model.checkpoint.read_state``) and the parse-time count checks
(``niva.cli.argtypes``): damaged checkpoints and impossible counts give that one line, never a traceback or a job
that does nothing.
"""

from __future__ import annotations

import shutil
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest

from niva.cli import main
from niva.model.checkpoint import CheckpointError, read_state
from niva.model.provenance import SHIPPED_CHECKPOINT
from niva.wosac.aggregate import bootstrap_resample_means


def _damaged_member(src: Path, dst: Path) -> None:
    """Flip one byte inside the stored data of the first tensor member (the zip's own CRC no longer matches)."""
    data = bytearray(src.read_bytes())
    with zipfile.ZipFile(src) as z:
        info = next(i for i in z.infolist() if i.filename.endswith("/data/0"))
    name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26: info.header_offset + 30])
    data[info.header_offset + 30 + name_len + extra_len + 3] ^= 0xFF
    dst.write_bytes(bytes(data))


@pytest.fixture
def bad_checkpoints(tmp_path: Path) -> dict[str, Path]:
    out = {"text": tmp_path / "notes.pt", "truncated": tmp_path / "cut.pt", "damaged": tmp_path / "flip.pt",
           "not_niva": tmp_path / "other.pt"}
    out["text"].write_text("this is not a checkpoint\n")
    out["truncated"].write_bytes(SHIPPED_CHECKPOINT.read_bytes()[:1000])
    _damaged_member(SHIPPED_CHECKPOINT, out["damaged"])
    import torch

    torch.save({"weights": [1, 2, 3]}, out["not_niva"])
    return out


@pytest.mark.parametrize("kind, expect", [
    ("text", "not a PyTorch checkpoint (a text file"),
    ("truncated", "truncated or corrupt file"),
    ("damaged", "CRC mismatch"),
    ("not_niva", "not a NIVA checkpoint"),
])
def test_bad_checkpoint_is_one_line_exit_2(bad_checkpoints, kind, expect, capsys):
    path = bad_checkpoints[kind]
    with pytest.raises(CheckpointError, match=expect.replace("(", r"\(")):
        read_state(path)
    assert main(["model-info", "--checkpoint", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("niva model-info: error: ") and str(path) in err[0] and expect in err[0]


def test_intact_checkpoint_still_loads(tmp_path):
    copy = tmp_path / "ok.pt"
    shutil.copy(SHIPPED_CHECKPOINT, copy)
    state = read_state(copy)
    assert {"model", "config"} <= set(state)


def test_debug_shows_the_traceback(bad_checkpoints):
    with pytest.raises(CheckpointError):
        main(["model-info", "--checkpoint", str(bad_checkpoints["text"]), "--debug"])


def test_missing_checkpoint_is_one_line(tmp_path, capsys):
    assert main(["model-info", "--checkpoint", str(tmp_path / "none.pt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no NIVA checkpoint there" in err[0]


@pytest.mark.parametrize("argv", [
    ["rollout", "--data", "x", "--out", "y", "--max-scenarios", "-1"],
    ["rollout", "--data", "x", "--out", "y", "--workers", "0"],
    ["rollout", "--data", "x", "--out", "y", "--batch-size", "0"],
    ["evaluate", "--rollouts", "x", "--bootstrap", "0"],
    ["evaluate", "--rollouts", "x", "--bootstrap", "-5"],
    ["eval-val", "--max-scenarios", "0"],
    ["train", "--max-steps", "0"],
    ["preprocess", "--data", "x", "--out", "y", "--workers", "0"],
    ["package", "--rollouts", "x", "--out", "y", "--max-shard-mb", "0"],
    ["inspect", "x", "--max-scenarios", "-3"],
    ["rollout", "--data", "x", "--out", "y", "--noise-rho", "1"],
    ["rollout", "--data", "x", "--out", "y", "--noise-rho", "-0.1"],
    ["rollout", "--data", "x", "--out", "y", "--road-guard-pivot", "0.7"],
])
def test_impossible_counts_are_refused_at_parse_time(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "must be" in err and "Traceback" not in err


def test_bootstrap_needs_a_resample():
    with pytest.raises(ValueError, match="at least one resample"):
        bootstrap_resample_means(np.ones((4, 2)), n_resamples=0)
