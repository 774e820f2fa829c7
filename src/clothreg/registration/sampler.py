"""Guided DDIM (η = 0) with seam stitching: the paper's manifold guidance (Sec. 3.3).

At each step:  ε̂ = ε_θ(x_t, t);  x̂0 = (x_t − √(1−ᾱ_t) ε̂)/√ᾱ_t  (Eq. 6);
V̂ = Ψ(x̂0) + mean;  d = term(V̂);  x_{t−1} = DDIM(x_t, ε̂, x̂0) − ρ ∇_{x_t} d,
the gradient taken through the U-Net, then x_{t−1} ← Φ(Ψ(x_{t−1})). After the last step,
the final denoising step is repeated with the schedule's final term.

The step is normalised per frame as in DPS (Chung et al. 2023): ρ ∇d / √d, so that ρ
does not depend on the number of targets or on their units. Its RMS over the map is
capped at ``max_step_rms`` (in units of the unit-variance noise): early in the reverse
process x̂0 amplifies x_t by 1/√ᾱ_t (~160 at t = 980), and a point-to-plane gradient
from unreliable nearest neighbours would otherwise throw the sample off the manifold.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from tqdm import tqdm

from clothreg.prior.schedule import ddim_step, predict_x0
from clothreg.registration.guidance import GuidanceTerm, MultiStageSchedule


class Layout(Protocol):
    def to_vertices(self, maps: torch.Tensor) -> torch.Tensor: ...
    def stitch(self, maps: torch.Tensor) -> torch.Tensor: ...


class Prior(Protocol):
    layout: Layout

    def timesteps(self, sample_steps: int | None = None) -> list[int]: ...
    def alpha_bar(self, t: int) -> torch.Tensor: ...
    def eps(self, x_t: torch.Tensor, t: int) -> torch.Tensor: ...


@dataclass(frozen=True)
class GuidanceSettings:
    sample_steps: int = 50
    rho: float = 1.0
    rho_late: float | None = None  # the late stage's and final repeats' step (None: rho)
    final_repeats: int = 5
    final_rho_ratio: float = 1.0  # the last final repeat's step over the first's (geometric)
    normalize_step: bool = True
    max_step_rms: float = 0.2
    stitch: bool = True  # x ← Φ(Ψ(x)) after every step (the seams' wedges agree)


@dataclass
class StepResult:
    x_prev: torch.Tensor  # stitched x_{t-1}
    x0: torch.Tensor  # x̂0 at this step (before guidance)
    distance: torch.Tensor  # [B] d(Ψ(x̂0))


def guided_step(prior: Prior, x_t: torch.Tensor, t: int, t_prev: int, term: GuidanceTerm,
                rho: float, normalize: bool = True, max_step_rms: float | None = None,
                stitch: bool = True) -> StepResult:
    """One guided DDIM step (η = 0) from ``t`` to ``t_prev`` (−1 = the clean signal)."""
    x_t = x_t.detach().requires_grad_(True)
    alpha_t = prior.alpha_bar(t).to(x_t)
    alpha_prev = prior.alpha_bar(t_prev).to(x_t)
    eps = prior.eps(x_t, t)
    x0 = predict_x0(x_t, eps, alpha_t)
    distance = term.distance(prior.layout.to_vertices(x0))
    (grad,) = torch.autograd.grad(distance.sum(), x_t)
    with torch.no_grad():
        scale = rho / torch.sqrt(distance.clamp_min(1e-12)) if normalize else \
            torch.full_like(distance, rho)
        x_prev = ddim_step(x_t, eps, alpha_t, alpha_prev, x0=x0)
        step = scale.view(-1, *([1] * (x_t.dim() - 1))) * grad
        if max_step_rms is not None:
            rms = step.flatten(1).pow(2).mean(1).sqrt()
            cap = (max_step_rms / rms.clamp_min(1e-12)).clamp(max=1.0)
            step = step * cap.view(-1, *([1] * (x_t.dim() - 1)))
        x_prev = x_prev - step
        if stitch:
            x_prev = prior.layout.stitch(x_prev)
    return StepResult(x_prev.detach(), x0.detach(), distance.detach())


def guided_sample(prior: Prior, schedule: MultiStageSchedule, x_T: torch.Tensor,
                  settings: GuidanceSettings,
                  callback: Callable[[int, StepResult], Any] | None = None,
                  progress: bool = False) -> torch.Tensor:
    """Register by guided reverse diffusion from the noise ``x_T`` [B, C, R, R]; returns x0."""
    timesteps = prior.timesteps(settings.sample_steps)
    late_rho = settings.rho if settings.rho_late is None else settings.rho_late
    x = prior.layout.stitch(x_T) if settings.stitch else x_T
    steps = len(timesteps)
    iterator = enumerate(timesteps)
    if progress:
        iterator = tqdm(iterator, total=steps, desc="guided DDIM", unit="step", leave=False)
    for i, t in iterator:
        t_prev = timesteps[i + 1] if i + 1 < steps else -1
        rho = settings.rho if schedule.is_early(steps - i) else late_rho
        result = guided_step(prior, x, t, t_prev, schedule.term_at(steps - i), rho,
                             settings.normalize_step, settings.max_step_rms, settings.stitch)
        x = result.x_prev
        if callback is not None:
            callback(steps - i, result)
    for rho in final_step_sizes(late_rho, settings.final_repeats, settings.final_rho_ratio):
        x = guided_step(prior, x, timesteps[-1], -1, schedule.final_term, rho,
                        settings.normalize_step, settings.max_step_rms, settings.stitch).x_prev
    return x


def final_step_sizes(rho: float, repeats: int, ratio: float) -> list[float]:
    """ρ of each final repeat, from ``rho`` down to ``rho * ratio`` geometrically.

    The normalised step ρ ∇d/√d has a constant length whatever the residual, so with a
    constant ρ the repeats end up circling the fit at a distance set by ρ; a decaying ρ
    lets them settle onto the scan surface (lower E_pt/E_ps).
    """
    if repeats <= 1:
        return [rho] * repeats
    return [rho * ratio ** (r / (repeats - 1)) for r in range(repeats)]
