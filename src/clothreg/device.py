"""Where torch runs: the device a setting names, and the CPU threads of a job."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import torch

from clothreg.config import check_device
from clothreg.errors import InputError

Item = TypeVar("Item")
Result = TypeVar("Result")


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


def map_on_threads(function: Callable[[Item], Result], items: Sequence[Item],
                   workers: int) -> list[Result]:
    """``[function(item) for item in items]``, on ``workers`` CPU threads at once.

    For many small independent network passes (SyNoRiM's test passes on 512 points),
    whose ops are too small for torch's intra-op threads to keep two cores busy: each
    worker runs whole items on one torch thread (torch's count is restored after), under
    the caller's grad mode. Every item is computed as the sequential map computes it on
    one thread, and the results come back in order.
    """
    if workers <= 1 or len(items) <= 1:
        return [function(item) for item in items]
    grad = torch.is_grad_enabled()

    def run(item: Item) -> Result:
        with torch.set_grad_enabled(grad):  # grad mode is per thread
            return function(item)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # before the pool: a new thread takes the count then
    try:
        with ThreadPoolExecutor(max_workers=min(workers, len(items))) as pool:
            return list(pool.map(run, items))
    finally:
        torch.set_num_threads(threads)
