"""The DDPM noise schedule and pure DDIM functions (tensors in, tensors out).

The β schedule comes from diffusers' ``DDPMScheduler`` (linear, 1e-4 .. 0.02 over
T = 1000 steps, paper Sec. 4.1), which is also what training uses to add noise. The
reverse-process arithmetic is written out here as small differentiable functions
rather than taken from ``DDIMScheduler.step`` because the guided registration sampler
needs the intermediate x̂0 (paper Eq. 6) and gradients through it, which the scheduler
object does not expose; ``tests/test_prior.py`` checks these functions against
``DDIMScheduler.step``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:  # diffusers: imported where used
    from diffusers import DDPMScheduler


def make_noise_scheduler(train_timesteps: int = 1000, beta_start: float = 1e-4,
                         beta_end: float = 0.02, beta_schedule: str = "linear",
                         prediction: str = "epsilon") -> DDPMScheduler:
    """The diffusers ``DDPMScheduler`` that defines the forward process."""
    from diffusers import DDPMScheduler

    return DDPMScheduler(num_train_timesteps=train_timesteps, beta_start=beta_start,
                         beta_end=beta_end, beta_schedule=beta_schedule,
                         prediction_type=prediction, clip_sample=False)


def alphas_cumprod(train_timesteps: int = 1000, beta_start: float = 1e-4,
                   beta_end: float = 0.02, beta_schedule: str = "linear") -> torch.Tensor:
    """ᾱ_t for t = 0 .. T-1 (float32 [T])."""
    scheduler = make_noise_scheduler(train_timesteps, beta_start, beta_end, beta_schedule)
    return scheduler.alphas_cumprod.to(torch.float32).clone()


def ddim_timesteps(train_timesteps: int, sample_steps: int) -> list[int]:
    """The S timesteps of the reverse process, descending ("leading" spacing as in
    diffusers' ``DDIMScheduler``): T=1000, S=50 gives 980, 960, ..., 20, 0."""
    if not 1 <= sample_steps <= train_timesteps:
        raise ValueError(f"sample_steps must be in [1, {train_timesteps}], got {sample_steps}")
    ratio = train_timesteps // sample_steps
    return [i * ratio for i in reversed(range(sample_steps))]


def alpha_bar_at(alphas: torch.Tensor, t: int) -> torch.Tensor:
    """ᾱ_t, with ᾱ_{-1} = 1 (the clean signal, like ``set_alpha_to_one``)."""
    return alphas[t] if t >= 0 else torch.ones((), dtype=alphas.dtype, device=alphas.device)


def _as_tensor(value: torch.Tensor | float, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def predict_x0(x_t: torch.Tensor, eps: torch.Tensor,
               alpha_bar_t: torch.Tensor | float) -> torch.Tensor:
    """Posterior mean x̂0 = x_t / √ᾱ_t − √((1−ᾱ_t)/ᾱ_t) ε (paper Eq. 6)."""
    a = _as_tensor(alpha_bar_t, x_t)
    return (x_t - torch.sqrt(1 - a) * eps) / torch.sqrt(a)


def predict_eps(x_t: torch.Tensor, x0: torch.Tensor,
                alpha_bar_t: torch.Tensor | float) -> torch.Tensor:
    """The noise implied by a data prediction: ε = (x_t − √ᾱ_t x0) / √(1−ᾱ_t)."""
    a = _as_tensor(alpha_bar_t, x_t)
    return (x_t - torch.sqrt(a) * x0) / torch.sqrt(1 - a)


def eps_x0_from_velocity(x_t: torch.Tensor, v: torch.Tensor,
                         alpha_bar_t: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
    """(ε, x0) of a v-prediction v = √ᾱ_t ε − √(1−ᾱ_t) x0 (Salimans & Ho 2022)."""
    a = _as_tensor(alpha_bar_t, x_t)
    return torch.sqrt(1 - a) * x_t + torch.sqrt(a) * v, torch.sqrt(a) * x_t - torch.sqrt(1 - a) * v


def snr_loss_weight(alpha_bar_t: torch.Tensor, prediction: str, gamma: float) -> torch.Tensor:
    """Min-SNR-γ weights (Hang et al. 2023) for a loss on the given prediction target.

    The weight of the x0 loss is min(SNR, γ); the ε and v losses are that loss scaled by
    SNR and SNR + 1, so their weights divide by those.
    """
    snr = alpha_bar_t / (1 - alpha_bar_t)
    clipped = torch.clamp(snr, max=gamma)
    divisor = {"epsilon": snr, "sample": torch.ones_like(snr), "v_prediction": snr + 1}
    return clipped / divisor[prediction]


def ddim_sigma(alpha_bar_t: torch.Tensor | float, alpha_bar_prev: torch.Tensor | float,
               eta: float, like: torch.Tensor) -> torch.Tensor:
    """σ_t(η) of DDIM (Song et al. 2021, Eq. 16); 0 for η = 0 (deterministic)."""
    a = _as_tensor(alpha_bar_t, like)
    a_prev = _as_tensor(alpha_bar_prev, like)
    return eta * torch.sqrt((1 - a_prev) / (1 - a)) * torch.sqrt(1 - a / a_prev)


def ddim_step(x_t: torch.Tensor, eps: torch.Tensor, alpha_bar_t: torch.Tensor | float,
              alpha_bar_prev: torch.Tensor | float, eta: float = 0.0,
              noise: torch.Tensor | None = None,
              x0: torch.Tensor | None = None) -> torch.Tensor:
    """One DDIM update x_t -> x_{t_prev}.

    ``x0`` may be passed when it was already computed (or modified, as guidance does);
    by default it is :func:`predict_x0` of ``eps``. ``noise`` is needed when η > 0.
    """
    if x0 is None:
        x0 = predict_x0(x_t, eps, alpha_bar_t)
    a_prev = _as_tensor(alpha_bar_prev, x_t)
    sigma = ddim_sigma(alpha_bar_t, alpha_bar_prev, eta, x_t)
    direction = torch.sqrt(torch.clamp(1 - a_prev - sigma**2, min=0.0)) * eps
    x_prev = torch.sqrt(a_prev) * x0 + direction
    if eta > 0:
        if noise is None:
            raise ValueError("ddim_step with eta > 0 needs noise")
        x_prev = x_prev + sigma * noise
    return x_prev
