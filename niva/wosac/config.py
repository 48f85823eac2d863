"""The WOSAC metric configs, read from the installed official package's own files.

Why not ``metrics.load_metrics_config``: it opens a path relative to the working directory (it breaks anywhere but
the site-packages root), knows only the 2025 config, and imports TensorFlow. Here the path is built from the
package location (``waymo_open_dataset`` is a namespace package, so ``__path__[0]``) and only protobuf is imported.
"""

from __future__ import annotations

import os
from pathlib import Path

from google.protobuf import text_format

from niva.errors import NivaError

# Challenge year -> file name inside waymo_open_dataset/wdl_limited/sim_agents_metrics/.
NAMED_CONFIGS: dict[str, str] = {
    "2024": "challenge_2024_config.textproto",
    "2025": "challenge_2025_sim_agents_config.textproto",
}


class MetricsConfigError(ValueError, NivaError):
    """A metric config name is unknown, or a textproto file is missing or does not parse."""


def package_config_dir() -> Path:
    """The folder of the installed package that holds the official config textprotos."""
    import waymo_open_dataset

    return Path(waymo_open_dataset.__path__[0]) / "wdl_limited" / "sim_agents_metrics"


def resolve_config_path(name_or_path: str | os.PathLike) -> Path:
    """``"2024"`` / ``"2025"`` -> the package's file; anything else is taken as a textproto path."""
    key = str(name_or_path)
    if key in NAMED_CONFIGS:
        return package_config_dir() / NAMED_CONFIGS[key]
    path = Path(key).expanduser()
    if not path.is_file():
        raise MetricsConfigError(
            f"metric config {key!r}: not one of {sorted(NAMED_CONFIGS)} and no such file"
        )
    return path


def load_metrics_config(name_or_path: str | os.PathLike = "2024"):
    """Parse a config into ``sim_agents_metrics_pb2.SimAgentMetricsConfig`` (no TensorFlow import)."""
    from waymo_open_dataset.protos import sim_agents_metrics_pb2

    path = resolve_config_path(name_or_path)
    config = sim_agents_metrics_pb2.SimAgentMetricsConfig()
    try:
        text_format.Parse(path.read_text(), config)
    except (OSError, text_format.ParseError) as exc:
        raise MetricsConfigError(f"metric config {path}: {exc}") from exc
    return config


def config_label(name_or_path: str | os.PathLike) -> str:
    """A short, stable label for reports: the year for named configs, else the file path."""
    key = str(name_or_path)
    return key if key in NAMED_CONFIGS else str(Path(key).expanduser().resolve())
