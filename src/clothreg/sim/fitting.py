"""Fit the mannequin into a user's garment: one body scale, and a placement per subject.

The garment keeps its shape and size; the body is scaled to it. Each subject, scaled by
the one common factor, is placed with its neck joint at the garment's neck opening (plus
a small offset searched for the most clearance) and its arms pointed along the sleeves,
from the shoulder joints to the sleeve openings. The scale is the largest at which every
subject fits inside the garment with ``CLEARANCE`` to spare at all but ``SNAG_SHARE`` of
its vertices (the signed distance of :func:`clothreg.sim.mannequin.signed_distance`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from clothreg.errors import InputError
from clothreg.sim.mannequin import Subject, signed_distance
from clothreg.sim.user_template import Openings

CLEARANCE = 0.003  # m between body and cloth at the start (the cloth's contact margin)
SNAG_SHARE = 0.001  # share of vertices that may start closer (contacts push them out)
SCALES = (0.6, 1.6)  # body scales tried; below the least, the garment is refused
SEARCH_POINTS = 3000  # vertices the search measures (all are checked at the end)


@dataclass(frozen=True)
class Dressing:
    """One subject dressed in the garment: the body, the cloth's start and the pose."""

    subject: Subject
    vertices: np.ndarray  # [V, 3] m, the garment placed on the body (its rest shape)
    pose: dict  # the dressing pose (arms along the sleeves)
    clearance: float  # m, the SNAG_SHARE quantile of the signed distance


def scaled_subject(subject: Subject, scale: float) -> Subject:
    return Subject(subject.name, subject.height * scale, subject.girth * scale)


def sleeve_pose(subject: Subject, sleeve_l: np.ndarray, sleeve_r: np.ndarray) -> dict:
    """Shoulder angles (mannequin convention) that point each upper arm at its sleeve."""
    joints = subject.rest_joints()
    pose = {}
    for side, target, sign in (("l", sleeve_l, 1.0), ("r", sleeve_r, -1.0)):
        d = target - joints[f"shoulder_{side}"]
        d = d / np.linalg.norm(d)
        # rest arm along ±x; Ry lowers it, Rz swings it forward (mirrored on the right)
        ry = float(np.degrees(-np.arcsin(np.clip(d[2], -1.0, 1.0))))
        rz = float(np.degrees(np.arctan2(d[1], sign * d[0])))
        pose[f"shoulder_{side}"] = (0.0, ry, rz)
    return pose


def _body_distance(points: np.ndarray, subject: Subject, pose: dict) -> np.ndarray:
    types = np.array([g[1] for g in subject.geom_table])
    sizes = np.stack([g[5] for g in subject.geom_table])
    pos, quat = subject.geom_poses(pose)
    return signed_distance(points, types, sizes, pos, quat)


class _Garment:
    """The garment in its own axes (metres, neck opening at the origin)."""

    def __init__(self, vertices_mm: np.ndarray, openings: Openings) -> None:
        def local(p: np.ndarray) -> np.ndarray:
            return (p - openings.neck.centre) @ openings.rotation.T / 1000.0

        self.vertices = local(vertices_mm)
        step = max(1, len(vertices_mm) // SEARCH_POINTS)
        self.sample = self.vertices[::step]
        self.sleeves = local(openings.sleeve_l.centre), local(openings.sleeve_r.centre)

    def dress(self, subject: Subject, offset: np.ndarray, full: bool = False) -> Dressing:
        shift = subject.rest_joints()["neck"] + offset
        pose = sleeve_pose(subject, self.sleeves[0] + shift, self.sleeves[1] + shift)
        points = (self.vertices if full else self.sample) + shift
        gap = float(np.quantile(_body_distance(points, subject, pose), SNAG_SHARE,
                                method="lower"))
        return Dressing(subject, self.vertices + shift, pose, gap)

    def best_placement(self, subject: Subject) -> Dressing:
        """The offset of the neck joint (front-back, up-down) with the most clearance."""
        centre = np.zeros(3)
        for step in (0.02, 0.006):
            grid = [centre + np.array([0.0, dy, dz]) for dy in step * np.arange(-2, 3)
                    for dz in step * np.arange(-2, 3)]
            centre = max(grid, key=lambda o: self.dress(subject, o).clearance)
        return self.dress(subject, centre, full=True)


def fit_mannequin(vertices_mm: np.ndarray, openings: Openings, subjects: list[Subject],
                  path: str | os.PathLike[str], iterations: int = 8) -> list[Dressing]:
    """Every subject, scaled by the largest common factor that fits, dressed (see module)."""
    garment = _Garment(vertices_mm, openings)

    def dressings(scale: float) -> list[Dressing] | None:
        out = [garment.best_placement(scaled_subject(s, scale)) for s in subjects]
        return out if min(d.clearance for d in out) >= CLEARANCE else None

    lo, hi = SCALES
    best = dressings(lo)
    if best is None:
        raise InputError(f"{path}: the mannequin cannot be fitted into this template (even at "
                         f"{lo:g}x its size the body pierces the garment)")
    top = dressings(hi)
    if top is not None:
        return top
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        fitted = dressings(mid)
        if fitted is None:
            hi = mid
        else:
            lo, best = mid, fitted
    return best
