"""How many GPUs a run has, and how many a job on a torch device asks for, without
importing torch (the workflow reads these when it parses, before any job runs)."""

from __future__ import annotations

import os
import subprocess
from functools import cache

from clothreg.errors import ConfigError


@cache
def gpus_here() -> int:
    """GPUs the jobs of this run may use: ``CLOTHREG_GPUS`` when set (a SLURM login node
    has none, its GPU nodes do), else the CUDA devices nvidia-smi lists (within
    ``CUDA_VISIBLE_DEVICES``), 0 without nvidia-smi."""
    given = os.environ.get("CLOTHREG_GPUS", "").strip()
    if given:
        if not given.isdigit():
            raise ConfigError(f"CLOTHREG_GPUS={given!r}: expected a number of GPUs (0, 1, ...)")
        return int(given)
    try:
        listed = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True,
                                timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return 0
    if listed.returncode != 0:
        return 0
    gpus = sum(line.startswith("GPU ") for line in listed.stdout.splitlines())
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        gpus = min(gpus, len([d for d in visible.split(",") if d.strip()]))
    return gpus


def gpus_for(device: str) -> int:
    """The ``gpu`` resource of a job whose torch device is ``device``: one for CUDA (for
    ``auto``, where this run has GPUs), none otherwise. ``--resources gpu=N`` then keeps
    two trainings off one GPU, and SLURM asks GPUs for exactly these jobs."""
    if device.startswith("cuda"):
        return 1
    return 1 if device == "auto" and gpus_here() else 0
