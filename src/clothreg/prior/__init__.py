"""The diffusion shape prior (paper Sec. 3.2): a DDPM over UV displacement maps.

Pure pieces for samplers (the guided registration sampler reuses them):
:func:`predict_x0`, :func:`ddim_step`, :func:`ddim_timesteps`, :func:`alphas_cumprod`;
a trained prior: :func:`load_prior` -> :class:`DiffusionPrior` with ``.eps(x_t, t)``,
``.x0(x_t, t)``, ``.layout``, ``.timesteps(S)``, ``.alpha_bar(t)``.
"""

from clothreg.prior.model import DiffusionPrior, build_unet, load_prior
from clothreg.prior.schedule import (
    alpha_bar_at,
    alphas_cumprod,
    ddim_step,
    ddim_timesteps,
    predict_eps,
    predict_x0,
)
from clothreg.prior.settings import PriorSettings

__all__ = [
    "DiffusionPrior",
    "PriorSettings",
    "alpha_bar_at",
    "alphas_cumprod",
    "build_unet",
    "ddim_step",
    "ddim_timesteps",
    "load_prior",
    "predict_eps",
    "predict_x0",
]
