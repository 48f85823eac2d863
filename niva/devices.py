"""The one reading of a device name: ``"auto"`` (or none) is CUDA when this machine has it, else the CPU.

Why here, in the base layer: the NIVA policy, the fast scoring engine and the ablation jobs all take a device
option, and ``"auto"`` must mean the same in each. PyTorch is imported only when a device is resolved.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

AUTO = "auto"


def resolve_device(name: "str | torch.device | None" = AUTO) -> "torch.device":
    """``None`` / ``"auto"``: ``cuda`` when available, else ``cpu``; any other name (``cpu``, ``cuda:1``) as given."""
    import torch

    if name is None or name == AUTO:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)
