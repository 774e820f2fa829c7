"""Guidance terms d(V̂, ·) of the paper's Eq. 7, and the schedule that picks them by step.

Each term maps predicted vertices [B, V, 3] (mm, normalised frame) to one distance per
frame [B]; targets are given per frame. Terms compose by :class:`WeightedSum`; a new
source of targets (another coarse registration, markers, ...) is just another term
instance: the sampler does not change.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import torch
import torch.nn.functional as F

from clothreg.neighbours import FixedPoints, nearest_index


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
        return self.per_target(vertices).sum(-1)

    def per_target(self, vertices: torch.Tensor) -> torch.Tensor:
        """[B, K]: ϱ(‖ṽ_k − v̂_k‖) of each target."""
        if self.indices is not None:
            vertices = vertices[:, self.indices]
        return huber(_safe_norm(self.targets.to(vertices) - vertices), self.delta)


def coarse_targets(targets: torch.Tensor, delta: float = 10.0) -> VertexTargets:
    """Dense per-vertex targets from a coarse registration (SyNoRiM by default)."""
    return VertexTargets(targets=targets, delta=delta)


def sparse_keypoints(positions: torch.Tensor, indices: torch.Tensor,
                     delta: float = 10.0) -> VertexTargets:
    """N_k tracked vertices (the paper's application experiment, Table 4)."""
    return VertexTargets(targets=positions, delta=delta, indices=indices)


def nearest_vertices(points: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
    """Index of the nearest vertex of each point: [B, P, 3], [B, V, 3] -> [B, P]."""
    return nearest_index(points, vertices)


def uncovered_plane_offsets(vertices: torch.Tensor, points: torch.Tensor,
                            normals: torch.Tensor, nearest_vertex: torch.Tensor,
                            nearest_point: torch.Tensor) -> torch.Tensor:
    """[B, V]: each vertex's offset (v − y_{M(v)})ᵀ n_{y_{M(v)}} from the tangent plane of
    its nearest scan point M(v), and 0 for the vertices that are the nearest vertex
    (``nearest_vertex`` [B, P]) of some scan point. ``nearest_point`` [B, V]: M.

    Eq. 7 sums over scan points, so a vertex no scan point picks gets no pull at all: where
    the prior has put a part away from the scan (a skirt's extrapolation frames), nothing
    brings it back. This term pulls only those vertices; the picked ones keep Eq. 7 alone.
    """
    index = nearest_point[..., None].expand(-1, -1, 3)
    offsets = ((vertices - torch.gather(points, 1, index))
               * torch.gather(normals, 1, index)).sum(-1)
    return offsets * ~picked_vertices(nearest_vertex, vertices.shape[1])


def picked_vertices(nearest_vertex: torch.Tensor, vertex_count: int) -> torch.Tensor:
    """[B, V] bool: the vertices that are the nearest vertex (``nearest_vertex`` [B, P]) of
    some scan point."""
    picked = torch.zeros((nearest_vertex.shape[0], vertex_count), dtype=torch.bool,
                         device=nearest_vertex.device)
    return picked.scatter_(1, nearest_vertex, True)


@dataclass
class PointToPlane:
    """Σ_i ϱ((y_i − N(V̂, y_i))ᵀ n_{y_i}) over the scan points (N = nearest vertex), plus
    ``uncovered_weight`` × Σ_v ϱ of :func:`uncovered_plane_offsets` (0: the paper's Eq. 7).

    ``points``/``normals`` [B, P, 3]. The nearest-vertex assignment is not differentiated
    (as in ICP); the gradient flows through the positions of the chosen vertices. It is
    recomputed every ``correspondence_every`` calls (1 = every call): where the vertices
    barely move between calls, as in the final repeats, the search is most of a step's
    cost and its answer hardly changes. The vertices' nearest scan points follow the same
    cadence.
    """

    points: torch.Tensor
    normals: torch.Tensor
    delta: float = 2.0
    correspondence_every: int = 1
    uncovered_weight: float = 0.0
    _nearest: torch.Tensor | None = field(default=None, init=False, repr=False)
    _nearest_point: torch.Tensor | None = field(default=None, init=False, repr=False)
    _scan: FixedPoints | None = field(default=None, init=False, repr=False)
    _calls: int = field(default=0, init=False, repr=False)

    def distance(self, vertices: torch.Tensor) -> torch.Tensor:
        points = self.points.to(vertices)
        normals = self.normals.to(vertices)
        if self._nearest is None or self._calls % self.correspondence_every == 0:
            self._nearest = nearest_vertices(points, vertices)
            if self.uncovered_weight > 0:
                self._nearest_point = self._scan_points(points).nearest(vertices)
        self._calls += 1
        matched = torch.gather(vertices, 1, self._nearest[..., None].expand(-1, -1, 3))
        offsets = ((points - matched) * normals).sum(-1)
        distance = huber(offsets, self.delta).sum(-1)
        if self.uncovered_weight > 0:
            uncovered = uncovered_plane_offsets(vertices, points, normals, self._nearest,
                                                self._nearest_point)
            distance = distance + self.uncovered_weight * huber(uncovered, self.delta).sum(-1)
        return distance

    def picked(self, vertex_count: int) -> torch.Tensor:
        """[B, V] bool: the vertices that are the nearest vertex of some scan point in the
        assignment of the last :meth:`distance` call."""
        if self._nearest is None:
            raise RuntimeError("PointToPlane.picked: call distance() first")
        return picked_vertices(self._nearest, vertex_count)

    def _scan_points(self, points: torch.Tensor) -> FixedPoints:
        if self._scan is None:  # the scan does not move: its search structure is built once
            self._scan = FixedPoints(points)
        return self._scan


@dataclass
class UnpickedTargets:
    """``targets``' terms summed over the vertices that ``scan_term`` left unpicked only: the
    early stage's targets hold the parts the scan does not reach, as a refinement's
    regulariser does.

    Put it after ``scan_term`` in a :class:`WeightedSum`, which evaluates its terms in
    order, so that it reads the assignment of the same step.
    """

    targets: VertexTargets
    scan_term: PointToPlane

    def distance(self, vertices: torch.Tensor) -> torch.Tensor:
        unpicked = ~self.scan_term.picked(vertices.shape[1])
        if self.targets.indices is not None:  # sparse keypoints: their own vertices
            unpicked = unpicked[:, self.targets.indices]
        return (self.targets.per_target(vertices) * unpicked).sum(-1)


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
