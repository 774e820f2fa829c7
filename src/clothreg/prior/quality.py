"""Prior-quality measures of sampled meshes (pure functions on arrays/tensors).

* distance to the nearest training frame: mean per-vertex distance (E_v, mm) to the
  closest of the training meshes, a memorisation / coverage check;
* edge-length distortion: |l_e - l_e^ref| / l_e^ref over the template's edges;
* seam gap: the distance between the 3D positions that the wedges of one seam vertex
  read from the map (before Ψ averages them). Stitching makes it (nearly) zero.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from clothreg.template import Template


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


def wedge_sampler(template: Template, resolution: int, mask: np.ndarray) -> sp.csr_matrix:
    """[W, R²] bilinear read of every wedge's UV, the same read Ψ does before it averages
    the wedges of a vertex (pixel centres at ``((col + .5) / R, 1 - (row + .5) / R)``,
    footprints restricted to the mask, as in :mod:`clothreg.uv`)."""
    from clothreg.uv import bilinear_footprints

    uv = template.uvs
    uv_px = np.stack([uv[:, 0] * resolution - 0.5, (1.0 - uv[:, 1]) * resolution - 0.5], 1)
    rows, pixels, weights = bilinear_footprints(uv_px, np.asarray(mask).ravel(), resolution)
    return sp.coo_matrix((weights, (rows, pixels)),
                         shape=(template.n_wedges, resolution * resolution)).tocsr()


def seam_gaps(maps: np.ndarray, sampler: sp.csr_matrix, template: Template,
              scale_mm: np.ndarray) -> np.ndarray:
    """[B, S] seam gap (mm) at each seam vertex: the largest distance between the
    positions its wedges read from the (normalised) maps [B, 3, R, R]."""
    maps = np.asarray(maps, dtype=np.float64)
    batch, channels = maps.shape[:2]
    flat = maps.reshape(batch, channels, -1).transpose(2, 0, 1).reshape(-1, batch * channels)
    per_wedge = (sampler @ flat).reshape(-1, batch, channels).transpose(1, 0, 2)
    per_wedge = per_wedge * np.asarray(scale_mm)  # [B, W, 3] mm
    seam = template.seam_vertices
    gaps = np.zeros((batch, len(seam)))
    wedges_of = {v: [] for v in seam}
    for wedge, vertex in enumerate(template.wedge_vertex):
        if vertex in wedges_of:
            wedges_of[vertex].append(wedge)
    for j, vertex in enumerate(seam):
        w = wedges_of[vertex]
        pts = per_wedge[:, w]  # [B, k, 3]
        diff = np.linalg.norm(pts[:, :, None] - pts[:, None, :], axis=-1)
        gaps[:, j] = diff.reshape(batch, -1).max(axis=1)
    return gaps
