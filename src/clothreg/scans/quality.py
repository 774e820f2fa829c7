"""How much of the surface a scan covers and how close its points lie to it."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def point_to_surface_distances(points: np.ndarray, vertices: np.ndarray,
                               faces: np.ndarray) -> np.ndarray:
    """[P] unsigned distance (mm) of each point to the triangle mesh (open3d)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.ascontiguousarray(points, np.float32))).numpy()


def coverage(points: np.ndarray, vertices: np.ndarray, radius_mm: float = 3.0) -> float:
    """Share of ground-truth vertices within ``radius_mm`` of a scan point."""
    distance, _ = cKDTree(points).query(vertices, distance_upper_bound=radius_mm)
    return float(np.isfinite(distance).mean())


def scan_quality(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                 radius_mm: float = 3.0, accurate_mm: float = 1.0) -> dict[str, float]:
    distances = point_to_surface_distances(points, vertices, faces)
    return {"coverage": coverage(points, vertices, radius_mm),
            "within_1mm": float((distances < accurate_mm).mean()),
            "median_distance_mm": float(np.median(distances)),
            "p99_distance_mm": float(np.percentile(distances, 99))}
