"""Compositional VAE (Bagautdinov et al. 2018) on the UV displacement maps (Table 2).

A hierarchical convolutional VAE: the encoder halves the map's resolution level by level;
the deepest ``len(latent_channels)`` levels each emit a spatial Gaussian code (coarsest
first). The decoder starts from the coarsest code and, going up, adds the projection of
each finer code to its features, so coarse codes carry the large deformation and finer
ones compose the detail on top (the paper's "compositional" latent space).

Training: masked MSE of the reconstruction plus ``kl_weight`` times the KL divergence (per
latent element). Test time: the codes start from the encoder's mean for SyNoRiM's result
(``UVLayout.to_map``) and are optimised with Adam for the point-to-plane distance (paper
Eq. 7, with the correspondences of :mod:`clothreg.baselines.refine`); with sparse
keypoints they start at 0 (the prior's mean), are fitted to the keypoints first, then to
the scan. Training and fit run on the model's device (the layout's operators moved there).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from clothreg.baselines.settings import VAESettings
from clothreg.neighbours import nearest_index


def _block(cin: int, cout: int, groups: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1),
                         nn.GroupNorm(min(groups, cout), cout), nn.SiLU())


class CompositionalVAE(nn.Module):
    def __init__(self, resolution: int, channels: tuple[int, ...] = (16, 32, 64, 64),
                 latent_channels: tuple[int, ...] = (8, 4), groups: int = 8) -> None:
        super().__init__()
        channels, latent_channels = tuple(channels), tuple(latent_channels)
        self.resolution = resolution
        self.latent_channels = latent_channels
        self.stem = _block(3, channels[0], groups)
        cins = (channels[0], *channels[:-1])
        self.down = nn.ModuleList(_block(a, b, groups, stride=2) for a, b in zip(cins, channels,
                                                                                   strict=True))
        depth = len(channels)
        # Latent level k (0 = coarsest) sits at encoder level depth-1-k.
        self.levels = [depth - 1 - k for k in range(len(latent_channels))]
        self.heads = nn.ModuleList(nn.Conv2d(channels[lvl], 2 * c, 1)
                                   for lvl, c in zip(self.levels, latent_channels, strict=True))
        self.inject = nn.ModuleList(nn.Conv2d(c, channels[lvl], 1)
                                    for lvl, c in zip(self.levels, latent_channels, strict=True))
        self.up = nn.ModuleList(_block(channels[i], cins[i], groups)
                                for i in range(depth))
        self.out = nn.Conv2d(channels[0], 3, 3, padding=1)

    def encode(self, maps: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Maps [B, 3, R, R] -> per latent level (mean, log-variance), coarsest first."""
        h = self.stem(maps)
        feats = []
        for down in self.down:
            h = down(h)
            feats.append(h)
        out = []
        for lvl, head in zip(self.levels, self.heads, strict=True):
            mu, logvar = head(feats[lvl]).chunk(2, dim=1)
            out.append((mu, logvar.clamp(-12.0, 8.0)))
        return out

    def decode(self, codes: list[torch.Tensor]) -> torch.Tensor:
        """Codes (coarsest first) -> maps [B, 3, R, R]."""
        depth = len(self.down)
        h = None
        for lvl in range(depth - 1, -1, -1):
            if lvl in self.levels:
                k = self.levels.index(lvl)
                term = self.inject[k](codes[k])
                h = term if h is None else h + term
            h = F.interpolate(self.up[lvl](h), scale_factor=2.0, mode="nearest")
        return self.out(h)

    @property
    def device(self) -> torch.device:
        return self.out.weight.device

    def zero_codes(self, batch: int) -> list[torch.Tensor]:
        sizes = [self.resolution // 2 ** (lvl + 1) for lvl in self.levels]
        return [torch.zeros(batch, c, s, s, device=self.device)
                for c, s in zip(self.latent_channels, sizes, strict=True)]


def build_vae(settings: VAESettings, resolution: int) -> CompositionalVAE:
    settings.check_resolution(resolution)
    return CompositionalVAE(resolution, settings.channels, settings.latent_channels,
                            settings.groups)


def vae_loss(model: CompositionalVAE, batch: torch.Tensor, mask: torch.Tensor,
             kl_weight: float, generator: torch.Generator) -> torch.Tensor:
    """Masked reconstruction MSE + kl_weight · mean KL of the codes (reparameterised)."""
    stats = model.encode(batch * mask)
    codes, kl = [], 0.0
    for mu, logvar in stats:
        # Drawn by the (CPU) training generator: the same draws on any device.
        noise = torch.randn(mu.shape, generator=generator).to(mu.device)
        codes.append(mu + torch.exp(0.5 * logvar) * noise)
        kl = kl + 0.5 * (mu * mu + logvar.exp() - 1.0 - logvar).mean()
    recon = model.decode(codes)
    weight = mask.expand_as(batch)
    mse = ((recon - batch) ** 2 * weight).sum() / weight.sum().clamp(min=1.0)
    return mse + kl_weight * kl


def make_vae_loss(model: CompositionalVAE, maps: np.ndarray, mask: torch.Tensor,
                  settings: VAESettings) -> Callable[[torch.Generator], torch.Tensor]:
    """The training loss of random batches; the maps are held on the model's device."""
    data = torch.from_numpy(np.array(maps, dtype=np.float32)).to(model.device)
    mask_f = mask.to(device=model.device, dtype=torch.float32)

    def loss_fn(generator: torch.Generator) -> torch.Tensor:
        index = torch.randint(0, len(data), (settings.batch_size,), generator=generator)
        return vae_loss(model, data[index.to(model.device)], mask_f, settings.kl_weight,
                        generator)

    return loss_fn


# --------------------------------------------------------------------------- test time


def fit_codes(model: CompositionalVAE, layout: Any, codes: list[torch.Tensor],
              points: np.ndarray, normals: np.ndarray, settings: VAESettings,
              keypoints: tuple[np.ndarray, np.ndarray] | None = None,
              seed: int = 0) -> tuple[np.ndarray, list[float]]:
    """Optimise one frame's codes ([1, c, s, s] each); returns (vertices [V, 3] mm, energies).

    ``keypoints`` = (indices [K], positions [K, 3] mm): fitted first for
    ``keypoint_iterations`` (Σ Huber distance, as the registration's keypoint term).
    ``layout`` is on the model's device (``UVLayout.to``), as are the codes.
    """
    from clothreg.baselines.refine import point_to_plane_energy
    from clothreg.registration.guidance import VertexTargets

    points, normals = np.asarray(points), np.asarray(normals)
    if settings.scan_points and len(points) > settings.scan_points:
        keep = np.random.default_rng(seed).choice(len(points), settings.scan_points,
                                                  replace=False)
        points, normals = points[keep], normals[keep]
    device = model.device
    y = torch.as_tensor(points, dtype=torch.float32, device=device)
    n = torch.as_tensor(normals, dtype=torch.float32, device=device)
    queries = torch.as_tensor(points, dtype=torch.float64, device=device)  # as given
    params = [c.detach().clone().requires_grad_(True) for c in codes]
    optimizer = torch.optim.Adam(params, lr=settings.fit_lr)
    model.requires_grad_(False)

    def vertices() -> torch.Tensor:
        return layout.to_vertices(model.decode(params))[0]

    schedule = []
    if keypoints is not None:
        term = VertexTargets(torch.as_tensor(keypoints[1], dtype=torch.float32,
                                             device=device)[None],
                             delta=10.0, indices=torch.as_tensor(keypoints[0], device=device))
        schedule += [("keypoints", term)] * settings.keypoint_iterations
    schedule += [("scan", None)] * settings.fit_iterations
    energies: list[torch.Tensor] = []  # read once at the end: no sync per iteration
    nearest = None
    for it, (kind, term) in enumerate(schedule):
        v = vertices()
        if kind == "keypoints":
            energy = term.distance(v[None]).sum()
        else:
            if nearest is None or it % settings.correspondence_every == 0:
                nearest = nearest_index(queries, v)
            energy = point_to_plane_energy(v, y, n, nearest, settings.huber_mm)
        energies.append(energy.detach())
        optimizer.zero_grad(set_to_none=True)
        energy.backward()
        optimizer.step()
    with torch.no_grad():
        return (vertices().cpu().numpy().astype(np.float32),
                torch.stack(energies).tolist() if energies else [])


def encode_mean(model: CompositionalVAE, layout: Any, targets: np.ndarray) -> list[torch.Tensor]:
    """The encoder's mean codes of a mesh [V, 3] mm (e.g. SyNoRiM's targets)."""
    with torch.no_grad():
        maps = layout.to_map(torch.as_tensor(np.asarray(targets), dtype=torch.float32,
                                             device=model.device))
        return [mu for mu, _ in model.encode(maps * layout.mask.to(maps.dtype))]
