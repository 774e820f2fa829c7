"""Unconditional DDIM sampling (S = 50, η = 0) with seam stitching after every step."""

from __future__ import annotations

import torch
from tqdm import tqdm

from clothreg.prior.model import DiffusionPrior
from clothreg.prior.schedule import ddim_step


def initial_noise(prior: DiffusionPrior, n: int, seed: int) -> torch.Tensor:
    """x_T ~ N(0, I) [n, 3, R, R], drawn on the CPU so a seed gives the same noise anywhere."""
    generator = torch.Generator().manual_seed(int(seed))
    r = prior.resolution
    return torch.randn(n, 3, r, r, generator=generator).to(prior.device)


@torch.no_grad()
def ddim_sample(prior: DiffusionPrior, n: int = 8, seed: int = 0, steps: int | None = None,
                eta: float | None = None, stitch: bool = True, batch_size: int = 16,
                progress: bool = False, x_T: torch.Tensor | None = None) -> torch.Tensor:
    """Draw ``n`` UV maps [n, 3, R, R] (normalised) from the prior.

    After every DDIM step the state is stitched, x' = Φ(Ψ(x)) (paper Sec. 3.2), so both
    sides of a seam carry the same values; ``stitch=False`` is the ablation.
    """
    steps = steps or prior.settings.sample_steps
    eta = prior.settings.eta if eta is None else eta
    x_T = initial_noise(prior, n, seed) if x_T is None else x_T.to(prior.device)
    generator = torch.Generator().manual_seed(int(seed) + 1)
    out = []
    for start in range(0, n, batch_size):
        x = x_T[start:start + batch_size]
        out.append(_sample_batch(prior, x, steps, eta, stitch, generator, progress))
    return torch.cat(out)


def _sample_batch(prior: DiffusionPrior, x: torch.Tensor, steps: int, eta: float,
                  stitch: bool, generator: torch.Generator, progress: bool) -> torch.Tensor:
    timesteps = prior.timesteps(steps)
    ratio = prior.settings.train_timesteps // steps
    for t in tqdm(timesteps, desc="DDIM", disable=not progress, leave=False):
        a_t, a_prev = prior.alpha_bar(t), prior.alpha_bar(t - ratio)
        eps = prior.eps(x, t)
        noise = None
        if eta > 0:
            noise = torch.randn(x.shape, generator=generator).to(x.device)
        x = ddim_step(x, eps, a_t, a_prev, eta=eta, noise=noise)
        if stitch:
            x = prior.layout.stitch(x)
    return x * prior.mask
