"""Nearest neighbours of point sets, on whatever torch device the points are.

The learned and iterative stages (SyNoRiM's graphs, the guidance, the refinements, the
VAE's fit, 3D-CODED's Chamfer) search neighbours inside their loops, on detached
positions; the indices carry no gradient (it flows through the gathered points). On a GPU
scipy would copy every query to the host and back, so there the search is a brute force
over chunks of float64 distances. On the CPU a k-d tree costs no copy (``.numpy()`` of a
CPU tensor is a view) and is 10-40x faster than that brute force at the demo's sizes, so
CPU tensors take scipy's tree. Both compare exact float64 distances (not the cancelling
``|x|² + |y|² − 2 x·y`` expansion), so they choose the same neighbour wherever the
nearest is not a tie: a stage finds the same correspondences on either device.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

# Distances held at once per chunk (float64: 128 MiB), whatever the size of the clouds.
CHUNK_ELEMENTS = 1 << 24


def knn_indices(queries: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices [..., Q, k] into ``points`` [..., N, 3] of the k nearest points of each
    query [..., Q, 3], nearest first (the same leading dimensions on both); no gradient."""
    if queries.shape[:-2] != points.shape[:-2]:
        raise ValueError(f"knn_indices: batch shapes {tuple(queries.shape[:-2])} and "
                         f"{tuple(points.shape[:-2])} differ")
    if not 1 <= k <= points.shape[-2]:
        raise ValueError(f"knn_indices: k={k} for {points.shape[-2]} points")
    if points.device.type == "cpu":
        return _kdtree_knn(queries, points, k)
    return chunked_knn(queries, points, k)


def nearest_index(queries: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Index [..., Q] of each query's nearest point (:func:`knn_indices` with k = 1)."""
    return knn_indices(queries, points, 1)[..., 0]


def chunked_knn(queries: torch.Tensor, points: torch.Tensor, k: int,
                chunk_elements: int = CHUNK_ELEMENTS) -> torch.Tensor:
    """:func:`knn_indices` by brute force on the points' device: float64 distances (float32
    on MPS, which has none) for as many queries at a time as ``chunk_elements`` allow."""
    dtype = torch.float32 if points.device.type == "mps" else torch.float64
    rows = max(1, chunk_elements // max(1, points[..., 0].numel()))
    target = points.to(dtype)
    with torch.no_grad():
        parts = []
        for part in torch.split(queries.to(dtype), rows, dim=-2):
            dist = torch.cdist(part, target, compute_mode="donot_use_mm_for_euclid_dist")
            parts.append(dist.argmin(-1, keepdim=True) if k == 1 else
                         dist.topk(k, dim=-1, largest=False, sorted=True).indices)
    return torch.cat(parts, dim=-2)


def _kdtree_knn(queries: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    batch = queries.shape[:-2]
    q = queries.detach().reshape(-1, *queries.shape[-2:]).double().numpy()
    p = points.detach().reshape(-1, *points.shape[-2:]).double().numpy()
    found = [cKDTree(pts).query(qs, k=k)[1].reshape(len(qs), k)
             for qs, pts in zip(q, p, strict=True)]
    return torch.from_numpy(np.stack(found).astype(np.int64)).reshape(*batch, -1, k)


class FixedPoints:
    """Nearest-point queries into points [B, N, 3] that stay fixed while the queries move
    (a scan, searched by a template's vertices at every guidance step): on the CPU the
    k-d trees are built once, not per query; elsewhere each query is :func:`chunked_knn`.
    The answers are those of :func:`nearest_index` on the same points."""

    def __init__(self, points: torch.Tensor) -> None:
        self.points = points.detach()
        self._trees = None
        if self.points.device.type == "cpu":
            self._trees = [cKDTree(p) for p in self.points.double().numpy()]

    def nearest(self, queries: torch.Tensor) -> torch.Tensor:
        """Index [B, Q] of each query's [B, Q, 3] nearest point."""
        if self._trees is None:
            return chunked_knn(queries, self.points, 1)[..., 0]
        q = queries.detach().double().cpu().numpy()
        found = [tree.query(qs, k=1)[1] for qs, tree in zip(q, self._trees, strict=True)]
        return torch.from_numpy(np.stack(found).astype(np.int64))
