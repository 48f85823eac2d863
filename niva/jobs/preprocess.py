"""``niva preprocess`` as a function: Scenario TFRecord shards -> the memory-mapped training cache (resumable)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any


def preprocess(data: str | os.PathLike | Sequence[str | os.PathLike], out: str | os.PathLike, *, workers: int = 1,
               map_spacing: float = 1.0, skip_corrupt: bool = False, progress: bool = True) -> dict[str, Any]:
    """Cache every scenario of ``data`` (a glob, file, folder or list of them) into ``out``, one ``.nsc`` file per
    shard (complete ones are kept); returns the cache manifest. A missing file or a corrupt record (without
    ``skip_corrupt``) raises."""
    from niva.data.cache import preprocess as build_cache
    from niva.data.womd import expand_paths

    return build_cache(expand_paths(data), out, workers=workers, map_spacing=map_spacing, skip_corrupt=skip_corrupt,
                       progress=progress)
