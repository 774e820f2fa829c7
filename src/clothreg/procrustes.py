"""Generalised Procrustes analysis (rotation + translation, no scale).

Pure array math; :func:`normalize_garment` is the stage that reads and writes files.
A rigid transform (R, t) maps a point p to ``p @ R.T + t``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pandas as pd

from clothreg.atomic import check_output_dir
from clothreg.config import Range, Settings
from clothreg.dataset import GarmentData, load_garment, write_garment
from clothreg.errors import InputError
from clothreg.io.read import load_npy
from clothreg.splits import CAPTURE, TRAINING_CAPTURE
from clothreg.template import Template


def kabsch(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best rotation and translation taking ``source`` onto ``target`` in least squares.

    Batched: ``source`` [..., V, 3] and ``target`` [..., V, 3] (broadcast), returns
    R [..., 3, 3] and t [..., 3].
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    mu_s = source.mean(axis=-2, keepdims=True)
    mu_t = target.mean(axis=-2, keepdims=True)
    cov = np.swapaxes(source - mu_s, -1, -2) @ (target - mu_t)  # [..., 3, 3]
    u, _, vt = np.linalg.svd(cov)
    # Reflection guard: flip the last singular direction where det < 0.
    d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
    flip = np.ones((*d.shape, 3))
    flip[..., 2] = d
    rotation = np.swapaxes(vt, -1, -2) @ (flip[..., :, None] * np.swapaxes(u, -1, -2))
    translation = mu_t[..., 0, :] - np.einsum("...ij,...j->...i", rotation, mu_s[..., 0, :])
    return rotation, translation


def apply_rigid(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """``points @ R.T + t``, batched over leading dimensions."""
    return np.einsum("...ij,...vj->...vi", rotation, points) + translation[..., None, :]


def invert_rigid(rotation: np.ndarray, translation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rot_inv = np.swapaxes(rotation, -1, -2)
    return rot_inv, -np.einsum("...ij,...j->...i", rot_inv, translation)


def rigid_icp(source: np.ndarray, target: np.ndarray, iterations: int = 30,
              trim: float = 0.9, tol_mm: float = 1e-3,
              from_centroids: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation taking ``source`` onto the point cloud ``target``.

    Each iteration pairs every source point with its nearest target point, keeps the
    ``trim`` fraction of closest pairs (scans are partial: occluded vertices would pull
    the fit) and solves Kabsch. Stops when the mean pair distance changes by < tol_mm.
    ``from_centroids`` starts from the translation between the two centroids (a scan far
    from the source's frame). scipy's cKDTree and Kabsch rather than open3d: the same
    result on every machine, and a trimmed fit that open3d's ICP does not offer.
    """
    from scipy.spatial import cKDTree

    source = np.asarray(source, dtype=np.float64)
    tree = cKDTree(np.asarray(target, dtype=np.float64))
    rotation, translation = np.eye(3), np.zeros(3)
    if from_centroids:
        translation = tree.data.mean(axis=0) - source.mean(axis=0)
    previous = np.inf
    for _ in range(iterations):
        moved = apply_rigid(source, rotation, translation)
        dist, nearest = tree.query(moved)
        keep = dist <= np.quantile(dist, trim)
        rotation, translation = kabsch(source[keep], tree.data[nearest[keep]])
        error = float(dist[keep].mean())
        if abs(previous - error) < tol_mm:
            break
        previous = error
    return rotation, translation


@dataclass(frozen=True)
class ProcrustesResult:
    mean: np.ndarray  # [V, 3] mean shape, in the reference's frame
    aligned: np.ndarray  # [F, V, 3] frames in the normalised frame
    rotations: np.ndarray  # [F, 3, 3] normalised -> world
    translations: np.ndarray  # [F, 3] normalised -> world
    iterations: int

    def to_world(self, vertices: np.ndarray, frame: int) -> np.ndarray:
        return apply_rigid(vertices, self.rotations[frame], self.translations[frame])


def generalized_procrustes(frames: np.ndarray, reference: np.ndarray | None = None,
                           tol: float = 1e-6, max_iter: int = 100) -> ProcrustesResult:
    """Align every frame rigidly to the mean shape, iterating until the mean is stable.

    The mean is defined up to a rigid motion; it is pinned to ``reference`` (default:
    the first frame) at every iteration, so the normalised frame is the reference's.
    ``tol`` is the largest change of any mean vertex between iterations (data units).
    """
    frames = np.asarray(frames, dtype=np.float64)
    reference = frames[0] if reference is None else np.asarray(reference, dtype=np.float64)
    mean, iterations, shift = reference, 0, np.inf
    while shift >= tol and iterations < max_iter:
        rot, trans = kabsch(frames, mean[None])
        new_mean = apply_rigid(frames, rot, trans).mean(axis=0)
        pin_rot, pin_trans = kabsch(new_mean, reference)
        new_mean = apply_rigid(new_mean, pin_rot, pin_trans)
        shift = float(np.abs(new_mean - mean).max())
        mean, iterations = new_mean, iterations + 1
    aligned, rot_world, trans_world = align_to(frames, mean)
    return ProcrustesResult(mean, aligned, rot_world, trans_world, iterations)


def align_to(frames: np.ndarray, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames [F, V, 3] rigidly aligned to a fixed ``shape`` [V, 3], with their
    normalised -> world rotations [F, 3, 3] and translations [F, 3]."""
    rot, trans = kabsch(np.asarray(frames, dtype=np.float64), np.asarray(shape)[None])
    rot_world, trans_world = invert_rigid(rot, trans)
    return apply_rigid(frames, rot, trans), rot_world, trans_world


@dataclass(frozen=True)
class NormalizeSettings(Settings):
    """The ``normalize`` config block."""

    BLOCK: ClassVar[str] = "normalize"
    RANGES: ClassVar = {"tol_mm": Range(exclusive_minimum=0), "max_iter": Range(minimum=1)}

    tol_mm: float = 1e-4  # stop when no vertex of the mean moves more than this
    max_iter: int = 100


def check_distinct_inputs(**folders: str | os.PathLike[str] | None) -> None:
    """The garment's frames, its capture and its registered training frames are three
    different folders: one given twice would put the same frames in training and test."""
    seen: dict[Path, str] = {}
    for option, folder in folders.items():
        if folder is None:
            continue
        key = Path(folder).resolve()
        if key in seen:
            raise InputError(f"{folder}: given as both --{seen[key]} and "
                             f"--{option.replace('_', '-')}")
        seen[key] = option.replace("_", "-")


def normalize_garment(data_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str],
                      settings: NormalizeSettings = NormalizeSettings(),
                      overwrite: bool = False,
                      capture_dir: str | os.PathLike[str] | None = None,
                      training_dir: str | os.PathLike[str] | None = None) -> ProcrustesResult:
    """Stage: Procrustes-normalise a garment folder; the template becomes the mean shape.

    ``training_dir``: a garment folder of registered real frames in the same topology (the
    garment's ``train_frames``), appended after the garment's frames before the analysis
    (they are training data, so they shape the mean) and flagged ``training_capture``
    (always training frames, :mod:`clothreg.splits`).
    ``capture_dir``: a garment folder of real frames in the same topology (the garment's
    ``test_frames``), aligned to that mean shape (they do not move it) and appended after
    the garment's frames, flagged ``capture`` (the test set, :mod:`clothreg.splits`).
    """
    check_output_dir(out_dir, inputs=(data_dir, capture_dir, training_dir), overwrite=overwrite)
    check_distinct_inputs(data=data_dir, capture=capture_dir, train_frames=training_dir)
    data = load_garment(data_dir)
    if training_dir is not None:
        data = with_training_capture(data, training_dir)
    result = generalized_procrustes(data.vertices, reference=data.template.vertices,
                                    tol=settings.tol_mm, max_iter=settings.max_iter)
    normalized = GarmentData(
        template=data.template.with_vertices(result.mean),
        vertices=result.aligned.astype(np.float32),
        frames=data.frames,
        meta={**data.meta, "normalized": True, "procrustes_iterations": result.iterations},
    )
    transforms = {"rotations": result.rotations, "translations": result.translations}
    if capture_dir is not None:
        normalized, transforms = append_capture(normalized, transforms, capture_dir)
    write_garment(out_dir, normalized, extra=transforms, overwrite=overwrite)
    return result


def with_training_capture(data: GarmentData, training_dir: str | os.PathLike[str]
                          ) -> GarmentData:
    """The garment with the frames of ``training_dir`` appended as they are (world
    coordinates: the Procrustes analysis aligns them with the rest)."""
    real = load_garment(training_dir)
    check_same_topology(real.template, data.template, training_dir)
    vertices = np.concatenate([np.asarray(data.vertices, np.float32),
                               np.asarray(real.vertices, np.float32)])
    meta = {**data.meta, "num_frames": len(vertices),
            "training_capture": {"source": real.meta.get("source"), "frames": len(real.vertices)}}
    return GarmentData(data.template, vertices,
                       with_flagged_rows(data.frames, real.frames, TRAINING_CAPTURE), meta)


def append_capture(normalized: GarmentData, transforms: dict[str, np.ndarray],
                   capture_dir: str | os.PathLike[str]
                   ) -> tuple[GarmentData, dict[str, np.ndarray]]:
    """The normalised garment and its transforms with the capture's frames appended,
    each aligned to the garment's mean shape (its template)."""
    capture = load_garment(capture_dir)
    check_same_topology(capture.template, normalized.template, capture_dir)
    aligned, rotations, translations = align_to(capture.vertices, normalized.template.vertices)
    vertices = np.concatenate([normalized.vertices, aligned.astype(np.float32)])
    meta = {**normalized.meta, "num_frames": len(vertices),
            "capture": {"source": capture.meta.get("source"), "frames": len(aligned)}}
    garment = GarmentData(normalized.template, vertices,
                          with_flagged_rows(normalized.frames, capture.frames, CAPTURE), meta)
    return garment, {"rotations": np.concatenate([transforms["rotations"], rotations]),
                     "translations": np.concatenate([transforms["translations"], translations])}


def check_same_topology(template: Template, reference: Template,
                        where: str | os.PathLike[str]) -> None:
    """Refuse frames of another mesh: E_v compares vertex by vertex."""
    if template.n_vertices != reference.n_vertices or not np.array_equal(template.faces,
                                                                         reference.faces):
        raise InputError(f"{where}: template has {template.n_vertices} vertices and "
                         f"{len(template.faces)} faces, the garment's {reference.n_vertices} "
                         f"and {len(reference.faces)} (real frames must be in its topology)")


def with_flagged_rows(frames: pd.DataFrame, appended: pd.DataFrame, flag: str) -> pd.DataFrame:
    """``frames`` and then the ``appended`` rows, numbered on and flagged in column ``flag``
    (:data:`CAPTURE` or :data:`TRAINING_CAPTURE`)."""
    start = len(frames)
    rows = appended.assign(frame=np.arange(start, start + len(appended)), **{flag: True})
    table = pd.concat([frames.assign(**{flag: False}), rows], ignore_index=True)
    for column in {CAPTURE, TRAINING_CAPTURE} & set(table.columns):  # one flag per row
        table[column] = table[column].astype("boolean").fillna(False).astype(bool)
    return table


def load_transforms(normalized_dir: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame normalised -> world transforms written by :func:`normalize_garment`."""
    return (load_npy(os.path.join(normalized_dir, "rotations.npy"), "rotations"),
            load_npy(os.path.join(normalized_dir, "translations.npy"), "translations"))
