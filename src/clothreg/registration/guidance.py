"""Guidance terms d(V̂, ·) of the paper's Eq. 7, and the schedule that picks them by step.

Each term maps predicted vertices [B, V, 3] (mm, normalised frame) to one distance per
frame [B]; targets are given per frame. Terms compose by :class:`WeightedSum`; a new
source of targets (another coarse registration, markers, ...) is just another term
instance: the sampler does not change.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree


class GuidanceTerm(Protocol):
    def distance(self, vertices: torch.Tensor) -> torch.Tensor:
        """[B, V, 3] predicted vertices -> [B] distance (differentiable)."""
        ...


def huber(x: torch.Tensor, delta: float) -> torch.Tensor:
    """The Huber function ϱ (quadratic below ``delta``, linear above), elementwise."""
    return F.huber_loss(x, torch.zeros_like(x), reduction="none", delta=delta)


def _safe_norm(x: torch.Tensor) -> torch.Tensor:
    # sqrt(|x|² + ε²): the plain norm has no gradient at 0, where guidance starts to agree.
    return torch.sqrt((x * x).sum(-1) + 1e-12)


@dataclass
class VertexTargets:
    """Σ_i ϱ(‖ṽ_i − v̂_i‖) over target positions of (some) template vertices.

    ``targets`` [B, K, 3]; ``indices`` [K] the template vertices they belong to (None =
    all vertices, as for a dense coarse registration such as SyNoRiM).
    """

    targets: torch.Tensor
    delta: float = 10.0
    indices: torch.Tensor | None = None

    def distance(self, vertices: torch.Tensor) -> torch.Tensor:
        if self.indices is not None:
            vertices = vertices[:, self.indices]
        targets = self.targets.to(vertices)
        return huber(_safe_norm(targets - vertices), self.delta).sum(-1)


def coarse_targets(targets: torch.Tensor, delta: float = 10.0) -> VertexTargets:
    """Dense per-vertex targets from a coarse registration (SyNoRiM by default)."""
    return VertexTargets(targets=targets, delta=delta)


def sparse_keypoints(positions: torch.Tensor, indices: torch.Tensor,
                     delta: float = 10.0) -> VertexTargets:
    """N_k tracked vertices (the paper's application experiment, Table 4)."""
    return VertexTargets(targets=positions, delta=delta, indices=indices)


def nearest_vertices(points: torch.Tensor, vertices: torch.Tensor,
                     chunk: int = 4096) -> torch.Tensor:
    """Index of the nearest vertex of each point: [B, P, 3], [B, V, 3] -> [B, P].

    On the CPU a k-d tree per frame (scipy): brute-force distances took half of a demo
    registration's time. On a GPU the brute-force search in chunks is the faster one.
    """
    with torch.no_grad():
        if vertices.device.type == "cpu":
            found = [cKDTree(v.double().numpy()).query(p.double().numpy())[1]
                     for p, v in zip(points, vertices, strict=True)]
            return torch.as_tensor(np.stack(found), dtype=torch.long)
        parts = [torch.cdist(points[:, i:i + chunk], vertices).argmin(-1)
                 for i in range(0, points.shape[1], chunk)]
    return torch.cat(parts, dim=1)


class NearestVertexSearch:
    """The nearest vertex of each of fixed scan points [B, P, 3] as the vertices move, exact.

    On the CPU a k-d tree search per frame and step was a third of a registration's time,
    and late in the sampler the vertices barely move. A full search keeps, per point, the
    gap g = d₂ − d₁ between its two nearest vertices. Once no vertex has moved more than m
    since, another vertex can only have come closer than the nearest one if g ≤ 2m
    (triangle inequality), so only those points are searched again; a full search starts
    afresh when more than ``refresh_share`` of them need it. On a GPU the brute-force
    search of :func:`nearest_vertices` runs every call.
    """

    def __init__(self, points: torch.Tensor, refresh_share: float = 0.1) -> None:
        self.points = points.detach().cpu().double().numpy()
        self.refresh_share = refresh_share
        self._reference: list[np.ndarray | None] = [None] * len(self.points)
        self._nearest: list[np.ndarray] = [np.empty(0, np.int64)] * len(self.points)
        self._gap: list[np.ndarray] = [np.empty(0)] * len(self.points)
        self.searched = 0  # points searched by the last call (all frames)

    def __call__(self, vertices: torch.Tensor) -> torch.Tensor:
        """[B, V, 3] -> [B, P] indices of the nearest vertices."""
        if vertices.device.type != "cpu":
            return nearest_vertices(torch.as_tensor(self.points, device=vertices.device,
                                                    dtype=vertices.dtype), vertices)
        current = vertices.detach().double().numpy()
        self.searched = 0
        found = [self._frame(b, frame) for b, frame in enumerate(current)]
        return torch.as_tensor(np.stack(found), dtype=torch.long)

    def _frame(self, b: int, vertices: np.ndarray) -> np.ndarray:
        reference, points = self._reference[b], self.points[b]
        if reference is None or reference.shape != vertices.shape:
            return self._full(b, vertices)
        moved = float(np.sqrt(((vertices - reference) ** 2).sum(-1)).max())
        # The margin covers rounding in the distances (mm, float64).
        stale = np.flatnonzero(self._gap[b] <= 2.0 * moved + 1e-9)
        if len(stale) > self.refresh_share * len(points):
            return self._full(b, vertices)
        nearest = self._nearest[b]
        if len(stale):
            nearest = nearest.copy()
            nearest[stale] = cKDTree(vertices).query(points[stale])[1]
            self.searched += len(stale)
        return nearest

    def _full(self, b: int, vertices: np.ndarray) -> np.ndarray:
        distances, indices = cKDTree(vertices).query(self.points[b], k=min(2, len(vertices)))
        distances, indices = distances.reshape(len(indices), -1), indices.reshape(len(indices), -1)
        self._reference[b] = vertices.copy()
        self._nearest[b] = indices[:, 0]
        self._gap[b] = (distances[:, 1] - distances[:, 0] if distances.shape[1] > 1
                        else np.full(len(distances), np.inf))
        self.searched += len(indices)
        return self._nearest[b]


@dataclass
class PointToPlane:
    """Σ_i ϱ((y_i − N(V̂, y_i))ᵀ n_{y_i}) over the scan points (N = nearest vertex).

    ``points``/``normals`` [B, P, 3]. The nearest-vertex assignment is recomputed at
    every call (:class:`NearestVertexSearch`) and is not differentiated (as in ICP); the
    gradient flows through the positions of the chosen vertices.
    """

    points: torch.Tensor
    normals: torch.Tensor
    delta: float = 2.0

    def __post_init__(self) -> None:
        self.nearest = NearestVertexSearch(self.points)

    def distance(self, vertices: torch.Tensor) -> torch.Tensor:
        points = self.points.to(vertices)
        normals = self.normals.to(vertices)
        nearest = self.nearest(vertices).to(vertices.device)
        matched = torch.gather(vertices, 1, nearest[..., None].expand(-1, -1, 3))
        offsets = ((points - matched) * normals).sum(-1)
        return huber(offsets, self.delta).sum(-1)


@dataclass
class WeightedSum:
    """Σ_k w_k d_k: several measurements at once (e.g. keypoints and point-to-plane)."""

    terms: list[GuidanceTerm]
    weights: list[float]

    def distance(self, vertices: torch.Tensor) -> torch.Tensor:
        return sum(w * term.distance(vertices) for term, w in zip(self.terms, self.weights,
                                                                     strict=True))


@dataclass
class MultiStageSchedule:
    """The paper's schedule: ``early`` for steps k > τ, ``late`` for k ≤ τ, ``final`` for the
    repeated last step. Steps are counted down S, S−1, ..., 1 over the DDIM trajectory.

    τ = S gives point-to-plane guidance only (no coarse stage); τ = 0 coarse only.
    """

    early: GuidanceTerm
    late: GuidanceTerm
    tau: int
    final: GuidanceTerm | None = None

    def is_early(self, step: int) -> bool:
        return step > self.tau

    def term_at(self, step: int) -> GuidanceTerm:
        return self.early if self.is_early(step) else self.late

    @property
    def final_term(self) -> GuidanceTerm:
        return self.final if self.final is not None else self.late
