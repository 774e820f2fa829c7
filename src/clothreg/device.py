"""Where torch runs: the device a setting names, and the CPU threads of a job."""

from __future__ import annotations

import torch

from clothreg.config import check_device
from clothreg.errors import InputError


def resolve_device(name: str) -> torch.device:
    """``auto`` (CUDA when there is one, else the CPU), ``cpu``, ``cuda``, ``cuda:N`` or
    ``mps``; a device that is not there is refused in one line."""
    check_device(name, "device")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"device {name!r} requested but CUDA is not available")
    return torch.device(name)


def set_threads(threads: int | None) -> None:
    """torch's CPU threads; ``None`` or 0 keeps torch's default."""
    if threads:
        torch.set_num_threads(int(threads))
