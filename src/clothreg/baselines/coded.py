"""3D-CODED (Groueix et al. 2018): a PointNet encoder and a template-deforming decoder.

The encoder maps a scan (a fixed-size random subset of its points) to a latent code; the
decoder, an MLP applied to every template vertex with the code appended, moves that vertex
(the original's "3D point translation"). Trained on the training scans with the
ground-truth registrations as supervision (mean squared vertex error), as the original
trains on synthetic correspondences. "3D-CODED opt." refines the code of each test scan by
Adam on the Chamfer distance between the decoded template and the scan (the original's
test-time optimisation).

Coordinates enter the networks divided by ``scale_mm`` (half the mean shape's extent), so
inputs and outputs are of order 1. Training and the optimisation run on the model's device.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from clothreg.baselines.settings import CodedSettings
from clothreg.neighbours import nearest_index


class Coded(nn.Module):
    def __init__(self, template: np.ndarray, scale_mm: float, latent: int = 256,
                 encoder_width: int = 64, decoder_width: int = 256) -> None:
        super().__init__()
        self.scale_mm = float(scale_mm)
        center = np.asarray(template, dtype=np.float64).mean(axis=0)
        self.register_buffer("center", torch.as_tensor(center, dtype=torch.float32))
        self.register_buffer("template", torch.as_tensor(
            (np.asarray(template) - center) / scale_mm, dtype=torch.float32))
        w = encoder_width
        self.encoder = nn.Sequential(nn.Conv1d(3, w, 1), nn.ReLU(), nn.Conv1d(w, 2 * w, 1),
                                     nn.ReLU(), nn.Conv1d(2 * w, 4 * w, 1), nn.ReLU(),
                                     nn.Conv1d(4 * w, latent, 1))
        self.project = nn.Sequential(nn.Linear(latent, latent), nn.ReLU(),
                                     nn.Linear(latent, latent))
        d = decoder_width
        self.decoder = nn.Sequential(nn.Linear(3 + latent, d), nn.ReLU(), nn.Linear(d, d // 2),
                                     nn.ReLU(), nn.Linear(d // 2, d // 4), nn.ReLU(),
                                     nn.Linear(d // 4, 3))

    @property
    def device(self) -> torch.device:
        return self.template.device

    def encode(self, points_mm: torch.Tensor) -> torch.Tensor:
        """Scans [B, P, 3] mm -> codes [B, latent] (max-pooled PointNet features)."""
        x = ((points_mm - self.center) / self.scale_mm).transpose(1, 2)
        return self.project(self.encoder(x).max(dim=2).values)

    def decode(self, codes: torch.Tensor, vertices: torch.Tensor | None = None) -> torch.Tensor:
        """Codes [B, latent] -> deformed template [B, V, 3] mm (or only ``vertices`` [K])."""
        template = self.template if vertices is None else self.template[vertices]
        b, k = len(codes), len(template)
        inputs = torch.cat([template.expand(b, k, 3),
                            codes[:, None, :].expand(b, k, codes.shape[1])], dim=-1)
        moved = template + self.decoder(inputs)
        return moved * self.scale_mm + self.center


def build_coded(settings: CodedSettings, template: np.ndarray,
                scale_mm: float | None = None) -> Coded:
    if scale_mm is None:
        scale_mm = float(np.ptp(np.asarray(template), axis=0).max() / 2.0)
    return Coded(template, scale_mm, settings.latent, settings.encoder_width,
                 settings.decoder_width)


def make_coded_loss(model: Coded, points: np.ndarray, truth: np.ndarray,
                    settings: CodedSettings) -> Callable[[torch.Generator], torch.Tensor]:
    """Mean squared vertex error (in units of scale_mm) on random scans, points, vertices.

    The data are held on the model's device; the draws come from the (CPU) training
    generator, the same on any device.
    """
    scans = torch.from_numpy(np.array(points, dtype=np.float32)).to(model.device)
    gt = torch.from_numpy(np.array(truth, dtype=np.float32)).to(model.device)
    n_points, n_vertices = scans.shape[1], gt.shape[1]

    def loss_fn(generator: torch.Generator) -> torch.Tensor:
        index = torch.randint(0, len(scans), (settings.batch_size,), generator=generator)
        pick = torch.randint(0, n_points, (settings.batch_size, settings.input_points),
                             generator=generator)
        index, pick = index.to(model.device), pick.to(model.device)
        batch = torch.gather(scans[index], 1, pick[..., None].expand(-1, -1, 3))
        verts = None
        if n_vertices > settings.decoder_vertices:
            verts = torch.randperm(n_vertices, generator=generator)[:settings.decoder_vertices]
            verts = verts.to(model.device)
        pred = model.decode(model.encode(batch), verts)
        target = gt[index] if verts is None else gt[index][:, verts]
        return (((pred - target) / model.scale_mm) ** 2).sum(-1).mean()

    return loss_fn


def input_subset(points: np.ndarray, count: int, seed: int) -> np.ndarray:
    """A fixed random subset of a scan's points (the encoder's input)."""
    points = np.asarray(points)
    if len(points) <= count:
        return points
    return points[np.random.default_rng(seed).choice(len(points), count, replace=False)]


def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric Chamfer distance (mean squared nearest distances both ways), [N,3], [M,3].

    Nearest neighbours searched without gradient (:mod:`clothreg.neighbours`), then the
    matched pairs' distances differentiated: the same value and gradient as through
    ``cdist(...).min()``, whose CPU backward costs ~0.5 s per call at demo size.
    """
    forward = ((a - b[nearest_index(a, b)]) ** 2).sum(-1).mean()
    backward = ((b - a[nearest_index(b, a)]) ** 2).sum(-1).mean()
    return forward + backward


def predict(model: Coded, points: np.ndarray, settings: CodedSettings, optimise: bool,
            seed: int = 0) -> tuple[np.ndarray, list[float]]:
    """One scan [P, 3] mm -> (vertices [V, 3] mm, Chamfer energies of the optimisation)."""
    model.requires_grad_(False)
    inputs = torch.as_tensor(input_subset(points, settings.input_points, seed),
                             dtype=torch.float32, device=model.device)[None]
    with torch.no_grad():
        code = model.encode(inputs)
    energies: list[torch.Tensor] = []  # read once at the end: no sync per iteration
    if optimise and settings.opt_iterations > 0:
        target = torch.as_tensor(input_subset(points, settings.opt_points, seed + 1),
                                 dtype=torch.float32, device=model.device) / model.scale_mm
        code = code.clone().requires_grad_(True)
        optimizer = torch.optim.Adam([code], lr=settings.opt_lr)
        for _ in range(settings.opt_iterations):
            energy = chamfer(model.decode(code)[0] / model.scale_mm, target)
            energies.append(energy.detach())
            optimizer.zero_grad(set_to_none=True)
            energy.backward()
            optimizer.step()
    with torch.no_grad():
        return (model.decode(code)[0].cpu().numpy().astype(np.float32),
                torch.stack(energies).tolist() if energies else [])
