"""The two simple coarse baselines.

* ``mean``: the Procrustes-aligned mean shape. In the normalised frame every frame is
  already Procrustes-aligned to the mean, so the targets are the mean shape itself.
* ``icp``: rigid ICP of the mean shape to the scan (point-to-point, trimmed), then every
  vertex snapped to its nearest scan point. Written here with scipy's cKDTree and the
  package's Kabsch solver rather than open3d so that it stays deterministic and light.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from clothreg.procrustes import apply_rigid, kabsch


def mean_shape_targets(mean: np.ndarray) -> np.ndarray:
    return np.asarray(mean, dtype=np.float32).copy()


def rigid_icp(source: np.ndarray, target: np.ndarray, iterations: int = 30,
              trim: float = 0.9, tol_mm: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation taking ``source`` onto the point cloud ``target``.

    Each iteration pairs every source point with its nearest target point, keeps the
    ``trim`` fraction of closest pairs (scans are partial: occluded vertices would pull
    the fit) and solves Kabsch. Stops when the mean pair distance changes by < tol_mm.
    """
    source = np.asarray(source, dtype=np.float64)
    tree = cKDTree(np.asarray(target, dtype=np.float64))
    rotation, translation = np.eye(3), np.zeros(3)
    previous = np.inf
    for _ in range(iterations):
        moved = apply_rigid(source, rotation, translation)
        dist, nearest = tree.query(moved)
        keep = dist <= np.quantile(dist, trim)
        rotation, translation = kabsch(source[keep], tree.data[nearest[keep]])
        error = float(dist[keep].mean())
        if abs(previous - error) < tol_mm:
            break
        previous = error
    return rotation, translation


def icp_snap_targets(mean: np.ndarray, points: np.ndarray, iterations: int = 30,
                     trim: float = 0.9) -> np.ndarray:
    """Rigid ICP of the mean shape to the scan, then nearest-scan-point snapping."""
    rotation, translation = rigid_icp(mean, points, iterations, trim)
    moved = apply_rigid(np.asarray(mean, dtype=np.float64), rotation, translation)
    _, nearest = cKDTree(points).query(moved)
    return np.asarray(points, dtype=np.float32)[nearest]
