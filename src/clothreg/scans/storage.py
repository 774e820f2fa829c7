"""Scan sets on disk: one ``.npz`` per garment and set, readable without a renderer.

Arrays: ``frames`` [N] int64 (rows of the garment's vertices.npy), ``points`` [N,P,3] and
``normals`` [N,P,3] float32 (mm, normalised frame; unit normals oriented toward the camera
that saw the point); optional ``split`` [N] str, ``camera_poses`` [C,4,4] (camera to
world, OpenCV axes), ``intrinsics`` [C,4] (fx, fy, cx, cy; pixel i spans [i, i+1)),
``image_size`` [2] (width, height), ``noise`` (kind) and ``noise_level`` (mm).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from clothreg.atomic import atomic_path, save_npz
from clothreg.errors import InputError
from clothreg.io.read import load_npz

REQUIRED = ("frames", "points", "normals")


@dataclass(eq=False)
class ScanSet:
    frames: np.ndarray  # [N] int64
    points: np.ndarray  # [N, P, 3] float32, mm
    normals: np.ndarray  # [N, P, 3] float32, unit
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.frames = np.asarray(self.frames, dtype=np.int64)
        n = len(self.frames)
        for name in ("points", "normals"):
            array = getattr(self, name)
            if array.ndim != 3 or array.shape[0] != n or array.shape[2] != 3:
                raise InputError(f"scan set: {name} has shape {array.shape}, expected [{n}, P, 3]")
        if self.points.shape != self.normals.shape:
            raise InputError("scan set: points and normals differ in shape")
        self._row = {int(f): i for i, f in enumerate(self.frames)}
        if len(self._row) != n:
            raise InputError("scan set: duplicate frame numbers")

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def num_points(self) -> int:
        return int(self.points.shape[1])

    def row(self, frame: int) -> int:
        try:
            return self._row[int(frame)]
        except KeyError:
            raise KeyError(f"frame {frame} is not in this scan set") from None

    def get(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(points [P,3], normals [P,3]) of one frame."""
        i = self.row(frame)
        return self.points[i], self.normals[i]

    def with_points(self, points: np.ndarray, normals: np.ndarray,
                    **extra: np.ndarray) -> ScanSet:
        return ScanSet(self.frames, points, normals, {**self.extra, **extra})

    def save(self, path: str | os.PathLike[str]) -> None:
        save_scans(path, self)


def save_scans(path: str | os.PathLike[str], scans: ScanSet, compress: bool = False) -> None:
    """Write atomically as an npz (no pickled objects).

    Not deflated by default: float32 point clouds shrink by only ~9 % and deflating them
    cost as much as a third of the scan stage's time. ``np.load`` reads both kinds.
    """
    arrays = {"frames": scans.frames, "points": scans.points.astype(np.float32),
              "normals": scans.normals.astype(np.float32), **scans.extra}
    if compress:
        save_npz(path, **arrays)
        return
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


def load_scans(path: str | os.PathLike[str]) -> ScanSet:
    """Read a scan set written by :func:`save_scans`."""
    arrays = load_npz(path, "scan set")
    missing = [name for name in REQUIRED if name not in arrays]
    if missing:
        raise InputError(f"{path}: scan set lacks arrays {missing}")
    try:
        return ScanSet(arrays.pop("frames"), arrays.pop("points"), arrays.pop("normals"), arrays)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from exc
