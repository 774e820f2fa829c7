"""Articulation augmentation of training pairs (pure numpy).

The extrapolation poses move parts of the garment (sleeves overhead, a skirt's front in a
high kick) farther than any training pose. A *bend* emulates such a motion: template
vertices beyond a random plane across the template (a soft step across it) turn about a
hinge axis through the cut in the current frame, like a limb about its joint. The
rotation is defined per template vertex, so it follows the garment's parts; scan points
take the angle of their nearest registered vertices, so the registered frame and its scan
move together and the ground-truth flow and correspondences stay exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class Bend:
    pivot: np.ndarray  # [3] mm, current frame
    axis: np.ndarray  # [3] unit
    angles: np.ndarray  # [V] radians per template vertex


def rotation_matrices(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """[N, 3, 3] rotations by ``angles`` [N] about one unit ``axis`` (Rodrigues)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    sin, cos = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + sin * k + (1.0 - cos) * (k @ k)


def random_bend(mean: np.ndarray, registered: np.ndarray, max_deg: float, softness: float,
                rng: np.random.Generator) -> Bend:
    """A hinge that turns an end part of the garment by an angle up to ``max_deg``.

    The cutting plane is near-perpendicular to a random axis of the normalised frame, in
    which limbs and joints lie roughly axis-aligned (sleeves along x, the legs along z),
    and it cuts off the last 5-40 % of the vertices along it: a sleeve, a hem, the front
    of a skirt, as a joint does (uniform cuts would mostly fold the garment's middle).
    The hinge passes through the cut's centre in the current frame, like a joint's axis.
    ``softness`` (mm) is the width of the step across the plane: a sharp step would tear
    the surface, a wide one bends it smoothly as cloth over a joint does.
    """
    normal = np.eye(3)[rng.integers(3)] * rng.choice([-1.0, 1.0]) + 0.2 * rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    height = mean @ normal
    cut = float(np.quantile(height, rng.uniform(0.6, 0.95)))
    ring = np.abs(height - cut) <= max(softness, np.abs(height - cut).min())
    axis = rng.normal(size=3)
    axis -= (axis @ normal) * normal  # a hinge lies in the cutting plane
    axis /= max(float(np.linalg.norm(axis)), 1e-12)
    step = 1.0 / (1.0 + np.exp(-np.clip((height - cut) / max(softness, 1e-6), -50.0, 50.0)))
    angle = np.deg2rad(rng.uniform(-max_deg, max_deg))
    return Bend(registered[ring].mean(axis=0).astype(np.float64), axis, angle * step)


def apply_bend(bend: Bend, points: np.ndarray, normals: np.ndarray | None,
               angles: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Points (and normals) turned about the bend's hinge by their own angles."""
    rot = rotation_matrices(bend.axis, angles)
    moved = np.einsum("nij,nj->ni", rot, points - bend.pivot) + bend.pivot
    turned = None if normals is None else np.einsum("nij,nj->ni", rot, normals)
    return moved, turned


def point_angles(bend: Bend, registered: np.ndarray, points: np.ndarray,
                 neighbours: int = 4) -> np.ndarray:
    """Each scan point's angle: inverse-distance mean over its nearest registered vertices."""
    dist, idx = cKDTree(registered).query(points, k=min(neighbours, len(registered)))
    dist, idx = np.atleast_2d(dist.T).T, np.atleast_2d(idx.T).T
    weights = 1.0 / np.maximum(dist, 1e-6)
    return (bend.angles[idx] * weights).sum(axis=1) / weights.sum(axis=1)


def articulate(mean: np.ndarray, registered: np.ndarray, points: np.ndarray,
               normals: np.ndarray, bends: int, max_deg: float, softness: float,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(registered [V, 3], points, normals) after ``bends`` successive random bends."""
    registered = np.asarray(registered, dtype=np.float64)
    points, normals = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    for _ in range(bends):
        bend = random_bend(mean, registered, max_deg, softness, rng)
        angles = point_angles(bend, registered, points)
        registered, _ = apply_bend(bend, registered, None, bend.angles)
        points, normals = apply_bend(bend, points, normals, angles)
    return registered, points, normals
