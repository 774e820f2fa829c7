"""The two simple coarse baselines.

* ``mean``: the Procrustes-aligned mean shape. In the normalised frame every frame is
  already Procrustes-aligned to the mean, so the targets are the mean shape itself.
* ``icp``: rigid ICP of the mean shape to the scan (point-to-point, trimmed), then every
  vertex snapped to its nearest scan point (:func:`clothreg.procrustes.rigid_icp`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from clothreg.procrustes import apply_rigid, rigid_icp


def mean_shape_targets(mean: np.ndarray) -> np.ndarray:
    return np.asarray(mean, dtype=np.float32).copy()


def icp_snap_targets(mean: np.ndarray, points: np.ndarray, iterations: int = 30,
                     trim: float = 0.9) -> np.ndarray:
    """Rigid ICP of the mean shape to the scan, then nearest-scan-point snapping."""
    rotation, translation = rigid_icp(mean, points, iterations, trim)
    moved = apply_rigid(np.asarray(mean, dtype=np.float64), rotation, translation)
    _, nearest = cKDTree(points).query(moved)
    return np.asarray(points, dtype=np.float32)[nearest]
