"""PCA shape prior (paper Table 2, "PCA"): per-vertex displacement from the mean shape.

Fit: scikit-learn's PCA on the flattened training displacements, keeping the fewest
components that explain ``variance`` (95 %) of their variance. Test time: the coefficients
by least squares to SyNoRiM's dense targets (every vertex) or to N_k keypoints.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from clothreg.errors import InputError
from clothreg.io.model_folder import WEIGHTS_FILE, load_model_folder, save_model_folder
from clothreg.io.read import reading

ARRAYS = ("mean_shape", "mean", "components", "explained_variance_ratio")


@dataclass
class PCAPrior:
    mean_shape: np.ndarray  # [V, 3] mm
    mean: np.ndarray  # [3V] mean displacement of the training frames
    components: np.ndarray  # [K, 3V] orthonormal rows
    explained_variance_ratio: np.ndarray  # [K]

    @property
    def n_components(self) -> int:
        return len(self.components)

    def decode(self, coefficients: np.ndarray) -> np.ndarray:
        """[N, K] -> vertices [N, V, 3] mm."""
        flat = np.asarray(coefficients) @ self.components + self.mean
        return (flat.reshape(len(flat), -1, 3) + self.mean_shape).astype(np.float32)

    def fit_targets(self, targets: np.ndarray, indices: np.ndarray | None = None) -> np.ndarray:
        """Least-squares coefficients [N, K] to target positions [N, K_v, 3] of the vertices
        ``indices`` (None: all vertices, e.g. SyNoRiM's dense targets)."""
        targets = np.asarray(targets, dtype=np.float64)
        rows = np.arange(len(self.mean_shape)) if indices is None else np.asarray(indices)
        flat_rows = (rows[:, None] * 3 + np.arange(3)).ravel()
        residual = (targets - self.mean_shape[rows]).reshape(len(targets), -1) \
            - self.mean[flat_rows]
        basis = self.components[:, flat_rows].T  # [3K_v, K]
        if indices is None:  # orthonormal rows: the least-squares solution is a projection
            return residual @ basis
        coefficients, *_ = np.linalg.lstsq(basis, residual.T, rcond=None)
        return coefficients.T

    def save(self, folder: str | os.PathLike[str], fingerprint: str,
             training: dict[str, Any] | None = None) -> None:
        """The PCA model folder: the arrays (float64) and config.json."""
        arrays = {name: np.asarray(getattr(self, name), dtype=np.float64) for name in ARRAYS}
        save_model_folder(folder, "pca", {"components": self.n_components}, arrays,
                          fingerprint, training)

    @classmethod
    def load(cls, folder: str | os.PathLike[str]) -> PCAPrior:
        saved = load_model_folder(folder, "pca", framework="numpy")
        with reading(saved.path / WEIGHTS_FILE, "PCA model"):
            return cls(**{name: saved.tensors[name] for name in ARRAYS})


def fit_pca(vertices: np.ndarray, mean_shape: np.ndarray, variance: float = 0.95,
            seed: int = 0) -> PCAPrior:
    """PCA of the displacements ``vertices`` [N, V, 3] − ``mean_shape`` keeping ``variance``."""
    from sklearn.decomposition import PCA

    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.ndim != 3 or len(vertices) < 2:
        raise InputError(f"PCA needs at least 2 training frames [N, V, 3], got {vertices.shape}")
    if not 0.0 < variance <= 1.0:
        raise InputError(f"baselines.pca.variance must lie in (0, 1], got {variance}")
    flat = (vertices - mean_shape).reshape(len(vertices), -1)
    n_components: float | int = variance if variance < 1.0 else min(flat.shape)
    pca = PCA(n_components=n_components, svd_solver="full", random_state=seed).fit(flat)
    return PCAPrior(mean_shape=np.asarray(mean_shape, dtype=np.float64), mean=pca.mean_,
                    components=pca.components_,
                    explained_variance_ratio=pca.explained_variance_ratio_)
