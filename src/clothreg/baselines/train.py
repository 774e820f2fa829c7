"""A resumable training loop for the learned baselines (VAE, 3D-CODED), as the prior's.

Every ``checkpoint_every`` steps the whole state (weights, Adam, the random generator, the
loss history) goes atomically to one checkpoint (:mod:`clothreg.io.model_folder`); a
killed job started again resumes from it when the fingerprint (settings, seed, data)
matches, and follows the same trajectory.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch
from tqdm import tqdm

from clothreg.io.model_folder import resume, save_checkpoint


def train_loop(model: torch.nn.Module, loss_fn: Callable[[torch.Generator], torch.Tensor],
               steps: int, lr: float, seed: int, fingerprint: str,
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
    checkpoint = Path(checkpoint) if checkpoint else None
    state = resume(checkpoint, fingerprint, desc)
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        losses = state["losses"].tolist()
        start = resumed_from = int(state["step"])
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
        if checkpoint is not None and (done % checkpoint_every == 0 or done == steps):
            save_checkpoint(checkpoint, fingerprint, done, model=model.state_dict(),
                            optimizer=optimizer.state_dict(), generator=generator.get_state(),
                            torch_rng=torch.get_rng_state(),
                            losses=torch.tensor(losses, dtype=torch.float64))
    bar.close()
    model.eval()
    return losses, resumed_from
