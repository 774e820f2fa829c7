"""The denoising network (diffusers' ``UNet2DModel``) and a trained prior as an object.

:class:`DiffusionPrior` is what the samplers use: ``.eps(x_t, t)`` (the noise estimate,
whatever the network was trained to predict), ``.x0(x_t, t)``, ``.layout`` (the UV
layout: Φ, Ψ, stitching), ``.timesteps(S)`` and ``.alpha_bar(t)``.

The network only ever sees ``x_t * mask``: pixels outside the UV charts carry no
signal (Φ leaves them 0), so masking its input keeps training and sampling consistent
whatever the sampler leaves there.
"""

from __future__ import annotations

import copy
import os
from typing import Any

import torch

from clothreg.config import PRECISIONS
from clothreg.errors import ConfigError, InputError
from clothreg.io.model_folder import load_model_folder, save_model_folder
from clothreg.io.read import reading
from clothreg.prior.schedule import (
    alpha_bar_at,
    alphas_cumprod,
    ddim_timesteps,
    eps_x0_from_velocity,
    predict_eps,
    predict_x0,
)
from clothreg.prior.settings import PriorSettings

LAYOUT_FILE = "layout.safetensors"


def unet_kwargs(settings: PriorSettings, resolution: int) -> dict[str, Any]:
    """Keyword arguments of ``UNet2DModel`` for the settings (also stored in config.json):
    at ``resolution / patch_size`` with ``3 patch_size²`` channels."""
    settings.check_resolution(resolution)
    levels = len(settings.block_out_channels)
    patch = settings.patch_size
    attn = set(settings.attention_levels)
    down = [("AttnDownBlock2D" if i in attn else "DownBlock2D") for i in range(levels)]
    up = [("AttnUpBlock2D" if i in attn else "UpBlock2D") for i in reversed(range(levels))]
    return {
        "sample_size": resolution // patch,
        "in_channels": 3 * patch**2,
        "out_channels": 3 * patch**2,
        "block_out_channels": list(settings.block_out_channels),
        "layers_per_block": settings.layers_per_block,
        "down_block_types": down,
        "up_block_types": up,
        "add_attention": settings.mid_attention,
        "attention_head_dim": settings.attention_head_dim,
        "norm_num_groups": settings.norm_num_groups,
        "dropout": settings.dropout,
    }


class PatchedUNet(torch.nn.Module):
    """A ``UNet2DModel`` on the map's p x p pixel blocks stacked as channels: the input
    goes through ``pixel_unshuffle`` and the output back through ``pixel_shuffle``, so
    the network maps a full-resolution map to one, as the plain U-Net does. Called like
    the U-Net (``net(x, t).sample``)."""

    def __init__(self, unet: torch.nn.Module, patch_size: int) -> None:
        super().__init__()
        self.unet = unet
        self.patch_size = patch_size

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor) -> Any:
        out = self.unet(torch.nn.functional.pixel_unshuffle(sample, self.patch_size), timestep)
        out.sample = torch.nn.functional.pixel_shuffle(out.sample, self.patch_size)
        return out


def build_unet(settings: PriorSettings, resolution: int) -> torch.nn.Module:
    """A freshly initialised network (initialise under ``torch.manual_seed``): the plain
    ``UNet2DModel``, or a :class:`PatchedUNet` for ``patch_size`` > 1."""
    from diffusers import UNet2DModel

    unet = UNet2DModel(**unet_kwargs(settings, resolution))
    return unet if settings.patch_size == 1 else PatchedUNet(unet, settings.patch_size)


def count_parameters(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bf16 natively: CPUs with AVX512-BF16 or AMX (elsewhere
    bf16 is emulated, slower than fp32), CUDA GPUs from Ampere on."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return device.type == "cpu" and (torch.cpu._is_avx512_bf16_supported()
                                     or torch.cpu._is_amx_tile_supported())


class DiffusionPrior:
    """A trained (or training) diffusion prior over the UV maps of one garment.

    Its network runs in fp32 unless :meth:`with_precision` says otherwise.
    """

    def __init__(self, unet: torch.nn.Module, layout: Any, settings: PriorSettings,
                 device: str | torch.device = "cpu") -> None:
        self.device = torch.device(device)
        self.autocast = False
        self.unet = unet.to(self.device)
        self.layout = layout.to(self.device)
        self.settings = settings
        self.alphas = alphas_cumprod(settings.train_timesteps, settings.beta_start,
                                     settings.beta_end).to(self.device)
        self._mask = self.layout.mask.to(torch.float32)

    @property
    def resolution(self) -> int:
        return int(self.layout.resolution)

    @property
    def map_shape(self) -> tuple[int, int, int]:
        """(C, R, R) of one UV map: x, y, z per pixel."""
        return (3, self.resolution, self.resolution)

    @property
    def mask(self) -> torch.Tensor:
        """[R, R] float 0/1 mask of the pixels that carry a value."""
        return self._mask

    def check_sample_steps(self, steps: int, where: str) -> None:
        """DDIM visits a subset of the training timesteps, so it cannot take more steps than
        the prior was trained with: refused when the prior is loaded, before any work."""
        if steps > self.settings.train_timesteps:
            raise ConfigError(f"{where}: sample_steps={steps} exceeds the prior's "
                              f"train_timesteps={self.settings.train_timesteps}")

    def timesteps(self, sample_steps: int | None = None) -> list[int]:
        return ddim_timesteps(self.settings.train_timesteps,
                              sample_steps or self.settings.sample_steps)

    def alpha_bar(self, t: int) -> torch.Tensor:
        return alpha_bar_at(self.alphas, int(t))

    def network(self, x_t: torch.Tensor, t: int | torch.Tensor) -> torch.Tensor:
        """The raw network output (ε, x0 or v, see ``settings.prediction``)."""
        if not torch.is_tensor(t):
            t = torch.full((x_t.shape[0],), int(t), device=x_t.device, dtype=torch.long)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.autocast):
            out = self.unet(x_t * self._mask.to(x_t.dtype), t).sample
        return out.to(x_t.dtype)

    def eps_and_x0(self, x_t: torch.Tensor, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(ε_θ(x_t, t), x̂0(x_t, t)) from one pass, whatever the network predicts (paper
        Eq. 6 for ε prediction); differentiable in ``x_t`` (guidance needs the gradient)."""
        out = self.network(x_t, t)
        alpha = self.alpha_bar(t).to(x_t.dtype)
        if self.settings.prediction == "epsilon":
            return out, predict_x0(x_t, out, alpha)
        if self.settings.prediction == "v_prediction":
            return eps_x0_from_velocity(x_t, out, alpha)
        return predict_eps(x_t, out, alpha), out

    def eps(self, x_t: torch.Tensor, t: int) -> torch.Tensor:
        if self.settings.prediction == "epsilon":  # the sampler's hot path: no x̂0 here
            return self.network(x_t, t)
        return self.eps_and_x0(x_t, t)[0]

    def x0(self, x_t: torch.Tensor, t: int) -> torch.Tensor:
        return self.eps_and_x0(x_t, t)[1]

    def with_precision(self, precision: str) -> DiffusionPrior:
        """This prior (same weights) with its network under bf16 autocast for ``"bf16"``
        where the device computes bf16 natively (fp32 elsewhere). Its output, and all that
        follows (Ψ, Φ, guidance), stays fp32."""
        if precision not in PRECISIONS:
            raise InputError(f"precision {precision!r}: expected one of {list(PRECISIONS)}")
        prior = copy.copy(self)
        prior.autocast = precision == "bf16" and native_bf16(self.device)
        return prior

    def eval(self) -> DiffusionPrior:
        self.unet.eval()
        return self

    def requires_grad_(self, flag: bool) -> DiffusionPrior:
        self.unet.requires_grad_(flag)
        return self


def save_prior(folder: str | os.PathLike[str], unet: torch.nn.Module, settings: PriorSettings,
               resolution: int, fingerprint: str, training: dict[str, Any] | None = None) -> None:
    """The prior's model folder (weights and config.json; the layout is saved beside)."""
    config = {"resolution": resolution, "settings": settings.to_dict(),
              "unet": unet_kwargs(settings, resolution)}
    save_model_folder(folder, "prior", config, unet.state_dict(), fingerprint, training)


def load_prior(folder: str | os.PathLike[str], device: str | torch.device = "cpu",
               layout: Any | None = None) -> DiffusionPrior:
    """Load a prior folder written by ``train-prior`` (EMA weights, config, layout)."""
    from clothreg.uv.layout import UVLayout

    saved = load_model_folder(folder, "prior")
    with reading(saved.config_path, "prior config"):
        settings = PriorSettings.from_dict(saved.config["settings"])
        resolution = int(saved.config["resolution"])
    if layout is None:
        layout = UVLayout.load(saved.path / LAYOUT_FILE)
    if int(layout.resolution) != resolution:
        raise InputError(f"{saved.path}: layout is {layout.resolution}px, prior was trained "
                         f"at {resolution}px")
    unet = saved.load_into(build_unet(settings, resolution))
    return DiffusionPrior(unet, layout, settings, device).eval()
