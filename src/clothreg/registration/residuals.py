"""Fit residuals of a registered mesh against its scan, and the failed-fit rule.

Without ground truth the scan is all a user has to judge a fit by: how far its points
lie from the mesh. A fit to the garment it was trained on leaves most scan points on
the mesh; a scan of something else (a sphere), or of the garment at the wrong scale,
leaves most of them far off, whatever the prior makes of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FitThresholds:
    """A fit fails when fewer than ``min_within`` of the scan points lie within
    ``within_mm`` of the mesh, or when the point-to-plane RMS exceeds ``max_rms_mm``.

    Chosen on the smoke and demo models (docs/registration.md, "Failed fits"): their real
    test scans keep ≥ 0.7 of the points within 5 mm and an RMS of a few mm; a sphere, a
    garment scanned in cm or scaled ×2 keep < 0.3 and an RMS of tens of mm.
    """

    within_mm: float = 5.0
    min_within: float = 0.5
    max_rms_mm: float = 15.0


def fit_residuals(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                  within_mm: float = 5.0) -> dict[str, float]:
    """Point-to-plane RMS (mm) of the scan points against the mesh's nearest surface
    point, and the share of points within ``within_mm`` of the surface."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))
    query = o3d.core.Tensor(np.asarray(points, dtype=np.float32))
    closest = scene.compute_closest_points(query)
    offsets = np.asarray(points, dtype=np.float64) - closest["points"].numpy()
    normals = closest["primitive_normals"].numpy().astype(np.float64)
    along = np.einsum("ij,ij->i", offsets, normals)
    distance = np.linalg.norm(offsets, axis=1)
    return {"p2p_rms_mm": float(np.sqrt(np.mean(along ** 2))),
            "within_5mm": float(np.mean(distance <= within_mm))}


def fit_problem(residuals: dict[str, float], thresholds: FitThresholds) -> str | None:
    """Why a fit failed (one phrase), or None when it passes."""
    within, rms = residuals["within_5mm"], residuals["p2p_rms_mm"]
    if within < thresholds.min_within:
        return (f"only {within:.0%} of the scan points lie within {thresholds.within_mm:g} mm "
                f"of the mesh (at least {thresholds.min_within:.0%} expected)")
    if rms > thresholds.max_rms_mm:
        return (f"point-to-plane RMS {rms:.1f} mm (at most {thresholds.max_rms_mm:g} mm "
                "expected)")
    return None
