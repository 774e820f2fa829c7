"""Prior-quality measures of sampled meshes (pure functions on arrays/tensors).

* distance to the nearest training frame: mean per-vertex distance (E_v, mm) to the
  closest of the training meshes, a memorisation / coverage check;
* edge-length distortion: |l_e - l_e^ref| / l_e^ref over the template's edges;
* seam gap: the distance between the 3D positions that the wedges of one seam vertex
  read from the map (before Ψ averages them). Stitching makes it (nearly) zero.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from clothreg.uv.layout import UVLayout


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """[E, 2] undirected edges of a triangle mesh."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(edges, axis=1), axis=0)


def edge_length_distortion(vertices: np.ndarray, reference: np.ndarray,
                           edges: np.ndarray) -> np.ndarray:
    """Relative edge-length change [B, E] of meshes [B, V, 3] against ``reference`` [V, 3]."""
    vertices = np.asarray(vertices, dtype=np.float64)
    ref = np.linalg.norm(reference[edges[:, 0]] - reference[edges[:, 1]], axis=-1)
    length = np.linalg.norm(vertices[:, edges[:, 0]] - vertices[:, edges[:, 1]], axis=-1)
    return np.abs(length - ref) / np.maximum(ref, 1e-9)


def decoded_chunks(layout: Any, maps: np.ndarray, chunk: int = 64) -> Iterator[np.ndarray]:
    """Ψ of maps [N, 3, R, R] in chunks of vertices [n, V, 3] (a large set stays on disk)."""
    for start in range(0, len(maps), chunk):
        batch = torch.from_numpy(np.array(maps[start:start + chunk], dtype=np.float32))
        with torch.no_grad():
            yield layout.to_vertices(batch.to(layout.device)).cpu().numpy()


def nearest_frame_distance(samples: np.ndarray,
                           frames: np.ndarray | list[np.ndarray]) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """For each sample [B, V, 3]: the mean vertex distance (mm) to the closest frame and
    that frame's index. ``frames`` may be an iterable of chunks [n, V, 3] (large sets)."""
    samples = torch.as_tensor(np.asarray(samples, dtype=np.float32))
    best = torch.full((len(samples),), float("inf"))
    best_index = torch.full((len(samples),), -1, dtype=torch.long)
    chunks = [frames] if isinstance(frames, np.ndarray) else frames
    offset = 0
    for chunk in chunks:
        chunk = torch.as_tensor(np.asarray(chunk, dtype=np.float32))
        for i, sample in enumerate(samples):
            dist = (chunk - sample).norm(dim=-1).mean(dim=-1)
            value, index = dist.min(dim=0)
            if value < best[i]:
                best[i], best_index[i] = value, index + offset
        offset += len(chunk)
    return best.numpy().astype(np.float64), best_index.numpy()


def seam_vertex_wedges(wedge_vertex: np.ndarray) -> list[np.ndarray]:
    """The wedge indices of every vertex with more than one wedge (the seam vertices),
    in vertex order."""
    wedge_vertex = np.asarray(wedge_vertex)
    order = np.argsort(wedge_vertex, kind="stable")
    counts = np.bincount(wedge_vertex)
    groups = np.split(order, np.cumsum(counts)[:-1])
    return [g for g in groups if len(g) > 1]


def seam_gaps_from_reads(reads_mm: np.ndarray, wedge_vertex: np.ndarray) -> np.ndarray:
    """[B, S] seam gap (mm): for each seam vertex the largest distance between the
    points its wedges read (``reads_mm`` [B, W, 3])."""
    reads_mm = np.asarray(reads_mm, dtype=np.float64)
    groups = seam_vertex_wedges(wedge_vertex)
    gaps = np.zeros((len(reads_mm), len(groups)))
    for j, wedges in enumerate(groups):
        pts = reads_mm[:, wedges]  # [B, k, 3]
        diff = np.linalg.norm(pts[:, :, None] - pts[:, None, :], axis=-1)
        gaps[:, j] = diff.reshape(len(reads_mm), -1).max(axis=1)
    return gaps


def seam_gaps(maps: np.ndarray | torch.Tensor, layout: UVLayout) -> np.ndarray:
    """[B, S] seam gap (mm) of normalised maps [B, 3, R, R]: the wedge reads of
    ``layout.read_wedges`` (before Ψ averages them), times the per-channel scale."""
    maps = torch.as_tensor(np.asarray(maps, dtype=np.float32)).to(layout.device)
    with torch.no_grad():
        reads = layout.read_wedges(maps).cpu().numpy()
    return seam_gaps_from_reads(reads * np.asarray(layout.scale_mm), layout.wedge_vertex)
