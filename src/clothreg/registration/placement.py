"""The rigid placement of a scan in the prior's normalised frame (where the training
frames were Procrustes-aligned to the mean shape), and the map back."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def rigid_icp(source: np.ndarray, target: np.ndarray,
              iterations: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Rigid ICP (open3d, point-to-point) from ``source`` onto ``target``: (R, t)."""
    import open3d as o3d

    def cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))

    init = np.eye(4)
    init[:3, 3] = target.mean(axis=0) - source.mean(axis=0)
    threshold = float(np.ptp(target, axis=0).max()) * 0.1
    result = o3d.pipelines.registration.registration_icp(
        cloud(source), cloud(target), threshold, init,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations))
    return result.transformation[:3, :3].copy(), result.transformation[:3, 3].copy()


@dataclass(frozen=True)
class AlignedScan:
    """A scan in the prior's normalised frame, with the rigid map back to its own."""

    points: np.ndarray  # [P, 3] normalised frame, mm
    normals: np.ndarray  # [P, 3]
    rotation: np.ndarray  # normalised -> scan coordinates
    translation: np.ndarray

    def to_world(self, vertices: np.ndarray) -> np.ndarray:
        from clothreg.procrustes import apply_rigid

        return apply_rigid(np.asarray(vertices, dtype=np.float64), self.rotation,
                           self.translation)

    def to_normalized(self, points: np.ndarray) -> np.ndarray:
        from clothreg.procrustes import apply_rigid, invert_rigid

        return apply_rigid(np.asarray(points, dtype=np.float64),
                           *invert_rigid(self.rotation, self.translation))

    def moved(self, rotation: np.ndarray, translation: np.ndarray) -> AlignedScan:
        """This scan with its normalised frame moved by x -> R x + t (the world unchanged)."""
        back = self.rotation @ rotation.T  # new normalised -> scan coordinates
        return AlignedScan(self.points @ rotation.T + translation, self.normals @ rotation.T,
                           back, self.translation - back @ translation)


def align_scan(mean: np.ndarray, points: np.ndarray, normals: np.ndarray,
               align: bool = True) -> AlignedScan:
    """Bring a scan into the normalised frame by rigid ICP of the mean shape onto it."""
    from clothreg.procrustes import apply_rigid, invert_rigid

    rotation, translation = rigid_icp(mean, points) if align else (np.eye(3), np.zeros(3))
    to_normalized = invert_rigid(rotation, translation)
    return AlignedScan(apply_rigid(np.asarray(points, dtype=np.float64), *to_normalized),
                       normals @ rotation, rotation, translation)
