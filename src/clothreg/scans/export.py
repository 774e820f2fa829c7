"""Scans of a scan set as PLY point clouds in world coordinates, as a user's capture
would give them (for ``register --model`` on frames with a ground truth)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from clothreg.atomic import atomic_dir
from clothreg.errors import InputError
from clothreg.scans.storage import ScanSet


def spread(frames: np.ndarray, count: int) -> np.ndarray:
    """``count`` frames evenly spread over ``frames`` (all of them for 0 or more)."""
    if count <= 0 or count >= len(frames):
        return np.asarray(frames)
    return np.asarray(frames)[np.linspace(0, len(frames) - 1, count).round().astype(int)]


def check_exportable(scans: ScanSet, n_frames: int, path: str | os.PathLike[str]) -> None:
    """Each scan's frame indexes the normalised dataset's transforms (a negative one would
    silently take another frame's), and its points are finite (a user's capture is)."""
    outside = scans.frames[(scans.frames < 0) | (scans.frames >= n_frames)]
    if len(outside):
        raise InputError(f"{path}: frame {outside[0]} is not a frame of the normalised "
                         f"dataset (0-{n_frames - 1})")
    finite = np.isfinite(scans.points).all(axis=(1, 2)) & np.isfinite(scans.normals).all(
        axis=(1, 2))
    if not finite.all():
        raise InputError(f"{path}: the scan of frame {scans.frames[~finite][0]} has NaN or "
                         "inf points or normals")


def export_scans_ply(scans_path: str | os.PathLike[str],
                     normalized_dir: str | os.PathLike[str], out: str | os.PathLike[str],
                     count: int = 0, world: bool = True, overwrite: bool = False) -> list[int]:
    """Write ``frame_<f>.ply`` (points and normals) of ``count`` scans, in world
    coordinates, or with ``world=False`` in the normalised frame they are stored in."""
    import open3d as o3d

    from clothreg.procrustes import apply_rigid, load_transforms
    from clothreg.scans import load_scans

    scans = load_scans(scans_path)
    rotations, translations = load_transforms(normalized_dir)
    check_exportable(scans, len(rotations), scans_path)
    if not world:
        rotations = np.tile(np.eye(3), (len(rotations), 1, 1))
        translations = np.zeros_like(translations)
    frames = spread(np.sort(scans.frames), count)
    with atomic_dir(out, overwrite=overwrite) as tmp:
        for frame in frames:
            points, normals = scans.get(int(frame))
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
                apply_rigid(points.astype(np.float64), rotations[frame], translations[frame])))
            cloud.normals = o3d.utility.Vector3dVector(normals.astype(np.float64)
                                                       @ rotations[frame].T)
            o3d.io.write_point_cloud(str(Path(tmp) / f"frame_{int(frame):06d}.ply"), cloud)
    return [int(f) for f in frames]
