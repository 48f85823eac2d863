"""Memory as the kernel counts it (``/proc/<pid>/status``), and the peak memory of one piece of work.

Why one module: the trainer's per-step peak memory, the metric benchmark's peak RSS and the tests that watch a
worker load TensorFlow read the same counters; the ``/proc`` parsing and the peak reset live here once. Linux only:
elsewhere the readers get None and :class:`PeakMemory` reports ``unavailable``.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch


def status_bytes(field: str, pid: int | str = "self") -> int | None:
    """A memory field of ``/proc/<pid>/status`` (``VmRSS``, ``VmHWM`` = peak RSS, ...) in bytes, or None when the
    process or the field does not exist."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    return None


def reset_peak_rss() -> bool:
    """Reset this process's peak RSS (``VmHWM``) to its current RSS (5 -> ``/proc/self/clear_refs``); False where
    the kernel does not allow it."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


class PeakMemory:
    """Peak memory of a repeated piece of work (a training step), the max over every ``begin()``/``end()`` pair:
    ``torch.cuda.max_memory_allocated`` on GPU; on CPU the rise of the process's peak RSS above the RSS at
    ``begin()``."""

    def __init__(self, device: torch.device):
        self.device = device
        self.kind = "cuda_max_memory_allocated" if device.type == "cuda" else "cpu_peak_rss_delta"
        self.peak = 0
        self._base = 0

    def begin(self) -> None:
        if self.device.type == "cuda":
            import torch

            torch.cuda.reset_peak_memory_stats(self.device)
            self._base = 0
            return
        rss = status_bytes("VmRSS") if reset_peak_rss() else None
        if rss is None:
            self.kind = "unavailable"
        else:
            self._base = rss

    def end(self) -> None:
        if self.device.type == "cuda":
            import torch

            self.peak = max(self.peak, int(torch.cuda.max_memory_allocated(self.device)))
        elif self.kind != "unavailable":
            self.peak = max(self.peak, (status_bytes("VmHWM") or 0) - self._base)
