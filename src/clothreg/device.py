"""Where torch runs: the device a setting names, and the CPU threads of a job."""

from __future__ import annotations

import torch

from clothreg.config import check_device
from clothreg.errors import InputError


def resolve_device(name: str) -> torch.device:
    """``auto`` (CUDA when there is one, else the CPU), ``cpu``, ``cuda``, ``cuda:N`` or
    ``mps``; a device that is not there is refused in one line.

    On CUDA, dense matmuls and convolutions run in TF32 (the networks' float32 results
    agree to about 1e-3 relative, well inside their training noise); the UV operators
    are sparse, which TF32 does not touch, so Φ, Ψ and the guidance stay exact float32.
    """
    check_device(name, "device")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"device {name!r} requested but CUDA is not available")
    if name.startswith("cuda"):
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    return torch.device(name)


def set_threads(threads: int | None) -> None:
    """torch's CPU threads; ``None`` or 0 keeps torch's default."""
    if threads:
        torch.set_num_threads(int(threads))
