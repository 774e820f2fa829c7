"""The paper's registration metrics (Sec. 4.1), one implementation for every method.

E_v  = mean_i ||v̂_i - v_i||                         (vertex error)
E_pt = mean_i |(v_i - N(V̂, v_i))ᵀ n_{v_i}|          (point-to-plane, ground truth -> result)
E_ps = mean_i |(v̂_i - N(V, v̂_i))ᵀ n_{v̂_i}|         (point-to-plane, result -> ground truth)

N(X, p) is the nearest *vertex* of X to p; normals are area-weighted vertex normals.
All inputs in millimetres, so the errors are in millimetres.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def area_weighted_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals, each the area-weighted sum of its faces' normals."""
    vertices = np.asarray(vertices, dtype=np.float64)
    tri = vertices[faces]
    # The cross product's length is twice the face area: summing it weights by area.
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def vertex_error(pred: np.ndarray, gt: np.ndarray) -> float:
    """E_v: mean Euclidean distance between corresponding vertices."""
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"shape mismatch: {pred.shape} vs {gt.shape}")
    return float(np.linalg.norm(pred - gt, axis=-1).mean())


def point_to_plane(source: np.ndarray, source_normals: np.ndarray,
                   target: np.ndarray) -> float:
    """mean_i |(s_i - N(target, s_i))ᵀ n_{s_i}|: each point against its nearest target vertex."""
    _, nearest = cKDTree(target).query(source)
    offsets = source - target[nearest]
    return float(np.abs(np.einsum("ij,ij->i", offsets, source_normals)).mean())


def point_to_plane_errors(pred: np.ndarray, gt: np.ndarray,
                          faces: np.ndarray) -> tuple[float, float]:
    """(E_pt, E_ps) for a result ``pred`` and ground truth ``gt`` in the same topology."""
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    e_pt = point_to_plane(gt, area_weighted_vertex_normals(gt, faces), pred)
    e_ps = point_to_plane(pred, area_weighted_vertex_normals(pred, faces), gt)
    return e_pt, e_ps


def frame_metrics(pred: np.ndarray, gt: np.ndarray, faces: np.ndarray) -> dict[str, float]:
    """All three metrics of one frame, in millimetres."""
    e_pt, e_ps = point_to_plane_errors(pred, gt, faces)
    return {"E_v": vertex_error(pred, gt), "E_pt": e_pt, "E_ps": e_ps}
