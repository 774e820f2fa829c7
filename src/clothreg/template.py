"""The garment template: one 3D position per vertex and one UV per wedge.

At a UV seam a vertex lies on several panels and so has several UV points
(wedges); faces index vertices and wedges separately.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from clothreg.errors import ConfigError, InputError
from clothreg.io.obj import read_obj, write_obj


@dataclass(frozen=True, eq=False)
class Template:
    vertices: np.ndarray  # [V, 3] float64, rest positions
    faces: np.ndarray  # [F, 3] int64, vertex indices
    uvs: np.ndarray  # [W, 2] float64, one UV point per wedge
    face_wedges: np.ndarray  # [F, 3] int64, wedge indices per corner
    wedge_vertex: np.ndarray  # [W] int64, the vertex each wedge belongs to

    @classmethod
    def from_obj(cls, path: str | os.PathLike[str]) -> Template:
        """Load a template OBJ, keeping every UV wedge."""
        obj = read_obj(path)
        if obj.face_uvs is None or len(obj.uvs) == 0:
            raise InputError(f"{path}: template has no UV coordinates (faces need v/vt indices)")
        if len(obj.faces) == 0:
            raise InputError(f"{path}: template has no faces")
        bad = int((~np.isfinite(obj.vertices)).any(axis=1).sum())
        if bad:
            raise InputError(f"{path}: {bad} template vertices have NaN or inf coordinates")
        if not np.isfinite(obj.uvs).all():
            raise InputError(f"{path}: template UV coordinates contain NaN or inf")
        return cls.from_arrays(obj.vertices, obj.faces, obj.uvs, obj.face_uvs)

    @classmethod
    def from_arrays(cls, vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray,
                    face_uvs: np.ndarray) -> Template:
        """Build from OBJ-style arrays; a wedge is each distinct (vertex, uv) corner pair."""
        # C order throughout: some writers (safetensors) silently mis-store other layouts.
        faces = np.ascontiguousarray(faces, dtype=np.int64)
        face_uvs = np.ascontiguousarray(face_uvs, dtype=np.int64)
        pairs = np.stack([face_uvs.ravel(), faces.ravel()], axis=1)
        # Sorting by uv index first keeps the file's vt order for ordinary files.
        unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
        return cls(
            vertices=np.ascontiguousarray(vertices, dtype=np.float64),
            faces=faces,
            uvs=np.ascontiguousarray(np.asarray(uvs, dtype=np.float64)[unique[:, 0]]),
            face_wedges=np.ascontiguousarray(inverse.reshape(faces.shape), dtype=np.int64),
            wedge_vertex=np.ascontiguousarray(unique[:, 1], dtype=np.int64),
        )

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_wedges(self) -> int:
        return len(self.uvs)

    @cached_property
    def wedges_per_vertex(self) -> np.ndarray:
        """[V] number of UV wedges of each vertex (>1 on seams, 0 if unreferenced)."""
        return np.bincount(self.wedge_vertex, minlength=self.n_vertices)

    @property
    def seam_vertices(self) -> np.ndarray:
        return np.flatnonzero(self.wedges_per_vertex > 1)

    def with_vertices(self, vertices: np.ndarray) -> Template:
        """The same topology and UVs at other positions (e.g. the mean shape)."""
        vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        if vertices.shape != self.vertices.shape:
            raise ValueError(f"expected {self.vertices.shape}, got {vertices.shape}")
        return Template(vertices, self.faces, self.uvs, self.face_wedges, self.wedge_vertex)

    def to_obj(self, path: str | os.PathLike[str]) -> None:
        write_obj(Path(path), self.vertices, self.faces, self.uvs, self.face_wedges)


def keypoint_indices(n_vertices: int, count: int, seed: int) -> np.ndarray:
    """The N_k tracked vertices: a fixed random subset, the same for every frame."""
    if count > n_vertices:
        raise ConfigError(f"registration: {count} keypoints but the template has {n_vertices} "
                          "vertices")
    return np.sort(np.random.default_rng(seed).choice(n_vertices, count, replace=False))
