"""Pairwise SyNoRiM between the mean template and a scan (after Huang et al., TPAMI 2022).

Three point networks share one architecture (:class:`PointBackbone`):

* the *descriptor* network gives unit descriptors whose mutual nearest neighbours are the
  putative matches (trained first, on ground-truth correspondences);
* the *basis* network gives M learned basis functions per point; the functional map C
  between the template's and the scan's bases is the Huber-robust least-squares fit
  (IRLS) over the matches;
* the *refinement* network corrects the flow: ``final = soft + refine(x, basis, soft)``,
  where ``basis`` is the basis-projected flow (the scan's coordinate functions moved to
  the template through C) and ``soft`` the soft-correspondence flow in spectral space.

Positions enter the networks in a fixed normalised frame (``(p - center) / scale``, from
the mean template), so absolute placement in the Procrustes frame is informative; normals
enter as the sign-free ``n nᵀ`` (the scan's normals face the camera, the template's face
outward). Flows are in the same normalised units; :meth:`Synorim.targets_mm` converts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from clothreg.coarse.backbone import PointBackbone, dilated_knn_graphs
from clothreg.coarse.fmap import (
    basis_flow,
    mutual_nearest,
    robust_fmap,
    soft_correspondence_flow,
)
from clothreg.coarse.settings import SynorimConfig

IN_CHANNELS = 9  # xyz + 6 entries of n nᵀ
FLOW_SCALE = 0.05  # refinement in/outputs in units of 5 % of the template radius
REFINE_CHANNELS = 9  # xyz, basis flow, soft flow


@dataclass
class Cloud:
    """One point set ready for the networks: normalised positions, features, kNN graph."""

    xyz: torch.Tensor  # [N, 3] normalised
    features: torch.Tensor  # [N, 9]
    knn: torch.Tensor  # [layers, N, k]


@dataclass
class Encoded:
    cloud: Cloud
    descriptors: torch.Tensor  # [N, D] unit
    basis: torch.Tensor  # [N, M]


def normal_features(normals: np.ndarray) -> np.ndarray:
    """The 6 distinct entries of n nᵀ: invariant to the normal's sign."""
    n = np.asarray(normals, dtype=np.float64)
    return np.stack([n[:, 0] ** 2, n[:, 1] ** 2, n[:, 2] ** 2, n[:, 0] * n[:, 1],
                     n[:, 0] * n[:, 2], n[:, 1] * n[:, 2]], axis=1)


def make_cloud(points_mm: np.ndarray, normals: np.ndarray, config: SynorimConfig,
               device: torch.device | str = "cpu") -> Cloud:
    """A cloud on ``device`` (its kNN graph searched there, from float64 positions)."""
    xyz = (np.asarray(points_mm, dtype=np.float64) - np.asarray(config.center)) / config.scale
    feats = np.concatenate([xyz, normal_features(normals)], axis=1)
    xyz64 = torch.from_numpy(xyz).to(device)
    return Cloud(xyz64.float(), torch.from_numpy(feats.astype(np.float32)).to(device),
                 dilated_knn_graphs(xyz64, config.k, config.layers, config.dilation))


class Synorim(nn.Module):
    def __init__(self, config: SynorimConfig) -> None:
        super().__init__()
        self.config = config
        w, nl = config.width, config.layers
        rel = 0 if config.absolute_positions else 3
        self.descriptor = PointBackbone(IN_CHANNELS, config.descriptor_dim, w, nl, rel)
        self.basis = PointBackbone(IN_CHANNELS, config.n_basis, w, nl, rel)
        self.refine = PointBackbone(REFINE_CHANNELS, 3, w, nl)
        self.log_temperature = nn.Parameter(torch.tensor(math.log(config.temperature_init)))

    def temperature(self) -> torch.Tensor:
        return self.log_temperature.exp().clamp_min(self.config.temperature_min)

    def describe(self, cloud: Cloud) -> torch.Tensor:
        return nn.functional.normalize(self.descriptor(cloud.features, cloud.knn), dim=-1)

    def encode(self, cloud: Cloud, descriptors: torch.Tensor | None = None) -> Encoded:
        desc = self.describe(cloud) if descriptors is None else descriptors
        return Encoded(cloud, desc, self.basis(cloud.features, cloud.knn))

    def matches(self, source: Encoded, target: Encoded) -> tuple[torch.Tensor, torch.Tensor]:
        """Mutual-nearest descriptor matches; relaxed to one-sided ones when too few."""
        with torch.no_grad():
            src, tgt = mutual_nearest(source.descriptors, target.descriptors,
                                      self.config.match_max_dist)
            if len(src) < 2 * self.config.n_basis:
                src, tgt = mutual_nearest(source.descriptors, target.descriptors, None)
            if len(src) < 2 * self.config.n_basis:
                dist = torch.cdist(source.descriptors, target.descriptors)
                src = torch.arange(len(dist), device=dist.device)
                tgt = dist.argmin(dim=1)
        return src, tgt

    def flow(self, source: Encoded, target: Encoded,
             matches: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """Flows (normalised units) of every source point: basis, soft, final, and C."""
        src, tgt = self.matches(source, target) if matches is None else matches
        cfg = self.config
        c, _ = robust_fmap(source.basis[src], target.basis[tgt], cfg.irls_iterations,
                           cfg.huber_k, cfg.ridge)
        x, y = source.cloud.xyz, target.cloud.xyz
        f_basis = basis_flow(source.basis, target.basis, c, x, y)
        f_soft = soft_correspondence_flow(source.basis, target.basis, c, x, y,
                                          self.temperature())
        inputs = torch.cat([x, f_basis / FLOW_SCALE, f_soft / FLOW_SCALE], dim=-1)
        f_final = f_soft + FLOW_SCALE * self.refine(inputs, source.cloud.knn)
        return {"basis": f_basis, "soft": f_soft, "final": f_final, "fmap": c}

    @property
    def device(self) -> torch.device:
        return self.log_temperature.device

    def targets_mm(self, source: Encoded, flow: torch.Tensor) -> np.ndarray:
        """Target positions (mm, normalised garment frame) of the source points."""
        xyz = (source.cloud.xyz + flow).detach().cpu().numpy().astype(np.float64)
        return (xyz * self.config.scale + np.asarray(self.config.center)).astype(np.float32)
