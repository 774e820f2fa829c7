"""The diffusion shape prior (paper Sec. 3.2): a DDPM over UV displacement maps.

Pure pieces for samplers (the guided registration sampler reuses them):
:func:`predict_x0`, :func:`ddim_step`, :func:`ddim_timesteps`, :func:`alphas_cumprod`;
a trained prior: :func:`load_prior` -> :class:`DiffusionPrior` with ``.eps(x_t, t)``,
``.x0(x_t, t)``, ``.layout``, ``.timesteps(S)``, ``.alpha_bar(t)``.
"""

import importlib
from typing import Any

# Imported on first use, so that the light settings module (which the workflow loads to
# check a config when it starts) does not pull in torch and diffusers.
_HOMES = {
    "DiffusionPrior": "model", "build_unet": "model", "load_prior": "model",
    "PriorSettings": "settings",
    **dict.fromkeys(("alpha_bar_at", "alphas_cumprod", "ddim_step", "ddim_timesteps",
                     "predict_eps", "predict_x0"), "schedule"),
}


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOMES[name]}"), name)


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
