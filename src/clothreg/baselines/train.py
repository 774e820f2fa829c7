"""A resumable training loop for the learned baselines (VAE, 3D-CODED), as the prior's.

Every ``checkpoint_every`` steps the whole state (weights, Adam, the random generator, the
loss history) goes atomically to one checkpoint that loads with
``torch.load(weights_only=True)``; a killed job started again resumes from it when the
fingerprint (settings, seed, data) matches, and follows the same trajectory.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from clothreg.atomic import atomic_path
from clothreg.errors import InputError
from clothreg.io.read import reading

CHECKPOINT_VERSION = 1


def fingerprint(**parts: Any) -> str:
    return json.dumps(parts, sort_keys=True, default=str)


def train_loop(model: torch.nn.Module, loss_fn: Callable[[torch.Generator], torch.Tensor],
               steps: int, lr: float, seed: int, key: str,
               checkpoint: str | Path | None = None, checkpoint_every: int = 100,
               on_step: Callable[[int, float], None] | None = None, desc: str = "train",
               progress: bool = True) -> tuple[list[float], int | None]:
    """Adam on ``loss_fn(generator)`` for ``steps`` steps; returns (losses, resumed_from).

    ``loss_fn`` draws all its randomness from the generator it is given (checkpointed).
    """
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    generator = torch.Generator().manual_seed(seed)
    losses: list[float] = []
    start, resumed_from = 0, None
    path = Path(checkpoint) if checkpoint else None
    if path is not None and path.is_file():
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # any unreadable file is reported the same way
            raise InputError(f"{path}: unreadable checkpoint ({exc})") from exc
        if state.get("fingerprint") == key and state.get("version") == CHECKPOINT_VERSION:
            model.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            generator.set_state(state["generator"])
            torch.set_rng_state(state["torch_rng"])
            losses = state["losses"].tolist()
            start = resumed_from = int(state["step"])
            print(f"resuming {desc} from step {start} ({path})", file=sys.stderr)
        else:
            print(f"{path}: settings or data changed; training from step 0", file=sys.stderr)
    model.train()
    bar = tqdm(range(start, steps), initial=start, total=steps, desc=desc,
               disable=not progress, mininterval=10.0)
    for step in bar:
        loss = loss_fn(generator)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        done = step + 1
        if on_step is not None:
            on_step(done, losses[-1])
        if path is not None and (done % checkpoint_every == 0 or done == steps):
            state = {"version": CHECKPOINT_VERSION, "fingerprint": key, "step": done,
                     "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                     "generator": generator.get_state(), "torch_rng": torch.get_rng_state(),
                     "losses": torch.tensor(losses, dtype=torch.float64)}
            with atomic_path(path) as tmp:
                torch.save(state, tmp)
    bar.close()
    model.eval()
    return losses, resumed_from


def save_weights(model: torch.nn.Module, path: str | Path, note: str) -> None:
    from safetensors.torch import save_file

    weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(weights, str(tmp), metadata={"clothreg": note})


def load_weights(model: torch.nn.Module, path: str | Path) -> torch.nn.Module:
    from safetensors.torch import load_file

    if not Path(path).is_file():
        raise InputError(f"{path}: no trained weights (run train-baseline first)")
    with reading(path, "model weights"):
        state = load_file(str(path))
    model.load_state_dict(state)
    return model.eval()
