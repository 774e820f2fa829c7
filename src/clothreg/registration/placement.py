"""The rigid placement of a scan in the prior's normalised frame (where the training
frames were Procrustes-aligned to the mean shape), and the map back."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
    from clothreg.procrustes import apply_rigid, invert_rigid, rigid_icp

    rotation, translation = (rigid_icp(mean, points, iterations=50, from_centroids=True)
                             if align else (np.eye(3), np.zeros(3)))
    to_normalized = invert_rigid(rotation, translation)
    return AlignedScan(apply_rigid(np.asarray(points, dtype=np.float64), *to_normalized),
                       normals @ rotation, rotation, translation)
