"""Fit residuals of a registered mesh against its scan, and the failed-fit rule.

Without ground truth the scan is all a user has to judge a fit by: how far its points
lie from the mesh. A fit to the garment it was trained on leaves most scan points on
the mesh; a scan of something else (a sphere), or of the garment at the wrong scale,
leaves most of them far off, whatever the prior makes of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from clothreg.config import Range, Settings
from clothreg.errors import ConfigError

# The residuals' share of scan points near the mesh is within this distance (the
# ``within_5mm`` column of every frames table).
WITHIN_MM = 5.0


@dataclass(frozen=True)
class FitThresholds(Settings):
    """A fit fails when fewer than ``min_within`` of the scan points lie within
    :data:`WITHIN_MM` of the mesh, when their point-to-plane RMS exceeds ``max_rms_mm``,
    or when the scan's extent (bounding-box diagonal) is not ``extent_ratio`` times the
    mesh's: a garment scanned in cm or inches lies on a patch of a full-size mesh.

    Chosen on the demo model's tshirt1 test scans (docs/registration.md, "Failed fits"):
    real scans keep >= 0.77 of their points within 5 mm, an RMS <= 5.8 mm and an extent
    ratio of 0.94-1.02; a sphere the garment's size keeps 0.66 and 9.1 mm, a plane 0.64
    and 41 mm, the garment scaled x2 0.15 and 86 mm, scaled x0.5, in cm or in inches an
    extent ratio of 0.57, 0.11 and 0.04. A noisy scanner's user lowers ``min_within``
    (``register --fit-rule``, the config's ``fit_rule`` for ``user_scans``; "Noisy scans"
    there): the wrong scans above still fail by their RMS or extent.
    """

    BLOCK: ClassVar[str] = "fit_rule"
    RANGES: ClassVar = {"min_within": Range(minimum=0, maximum=1),
                        "max_rms_mm": Range(exclusive_minimum=0),
                        "extent_ratio": Range(exclusive_minimum=0)}

    min_within: float = 0.7
    max_rms_mm: float = 8.0
    extent_ratio: tuple[float, float] = (0.75, 1.33)

    def check_values(self, where: str) -> None:
        ratio = self.extent_ratio
        if len(ratio) != 2 or not ratio[0] <= 1 <= ratio[1]:
            raise ConfigError(f"{where}.extent_ratio: {list(ratio)}; expected [low, high] "
                              "with low <= 1 <= high")


def fit_residuals(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                  within_mm: float = WITHIN_MM) -> dict[str, float]:
    """Point-to-plane RMS (mm) of the scan points against the mesh's nearest surface
    point, the share of points within ``within_mm`` of the surface, and the ratio of the
    scan's bounding-box diagonal to the mesh's."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))
    query = o3d.core.Tensor(np.asarray(points, dtype=np.float32))
    closest = scene.compute_closest_points(query)
    offsets = np.asarray(points, dtype=np.float64) - closest["points"].numpy()
    normals = np.nan_to_num(closest["primitive_normals"].numpy().astype(np.float64))
    distance = np.linalg.norm(offsets, axis=1)
    # A degenerate face (vertices snapped together, a collapsed fit) has no normal (NaN):
    # count the whole offset there, else the RMS is NaN and a broken mesh passes the rule.
    along = np.where(np.linalg.norm(normals, axis=1) > 0.5,
                     np.einsum("ij,ij->i", offsets, normals), distance)
    extent = np.linalg.norm(np.ptp(points, axis=0)) / np.linalg.norm(np.ptp(vertices, axis=0))
    return {"p2p_rms_mm": float(np.sqrt(np.mean(along ** 2))),
            "within_5mm": float(np.mean(distance <= within_mm)),
            "extent_ratio": float(extent)}


def fit_problem(residuals: dict[str, float], thresholds: FitThresholds) -> str | None:
    """Why a fit failed (one phrase), or None when it passes."""
    within, rms = residuals["within_5mm"], residuals["p2p_rms_mm"]
    low, high = thresholds.extent_ratio
    if not low <= residuals["extent_ratio"] <= high:
        return (f"the scan is {residuals['extent_ratio']:.2f} times the mesh's size "
                f"(expected {low:g}-{high:g}): wrong units or scale, or not this garment")
    if not within >= thresholds.min_within:  # not >=: NaN fails too
        return (f"only {within:.0%} of the scan points lie within {WITHIN_MM:g} mm "
                f"of the mesh (at least {thresholds.min_within:.0%} expected)")
    if not rms <= thresholds.max_rms_mm:
        return (f"point-to-plane RMS {rms:.1f} mm (at most {thresholds.max_rms_mm:g} mm "
                "expected)")
    return None


def fit_check(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
              thresholds: FitThresholds) -> dict[str, float | bool | str]:
    """The columns of a fit's row: its residuals, ``failed`` and why (``problem``, "" when
    it passes); one rule for a user's scans and for every benchmark row."""
    residuals = fit_residuals(points, vertices, faces)
    problem = fit_problem(residuals, thresholds)
    return {**residuals, "failed": problem is not None, "problem": problem or ""}
