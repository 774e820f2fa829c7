"""Reading the coarse stage's files: scan sets, split tables, the training data, the mean
template, and the coarse targets it writes (``coarse/<method>/<garment>/<set>.npz``)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from clothreg.dataset import load_garment
from clothreg.errors import InputError
from clothreg.io.read import load_npz, reading
from clothreg.splits import load_splits

if TYPE_CHECKING:  # torch: imported where used
    from clothreg.coarse.train import TrainingData


def read_scans(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frames [N], points [N,P,3], normals [N,P,3]) of a scan set, checked."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: scan set not found")
    npz = load_npz(path, "scan set")
    missing = [k for k in ("frames", "points", "normals") if k not in npz]
    if missing:
        raise InputError(f"{path}: scan set lacks arrays {missing}")
    frames = np.asarray(npz["frames"], dtype=np.int64)
    points = np.asarray(npz["points"], dtype=np.float32)
    normals = np.asarray(npz["normals"], dtype=np.float32)
    if points.ndim != 3 or points.shape[-1] != 3 or normals.shape != points.shape \
            or len(frames) != len(points):
        raise InputError(f"{path}: expected frames [N], points and normals [N,P,3]; got "
                         f"{frames.shape}, {points.shape}, {normals.shape}")
    return frames, points, normals


def load_training_data(normalized_dir: str | os.PathLike[str], splits_path: str | os.PathLike[str],
                       scans_path: str | os.PathLike[str]) -> TrainingData:
    """The mean template, and each training scan with its registered frame."""
    from clothreg.coarse.train import TrainingData

    garment = load_garment(normalized_dir)
    table = load_splits(splits_path)
    frames, points, normals = read_scans(scans_path)
    train_frames = set(table.loc[table["split"] == "train", "frame"].astype(int))
    leaked = sorted(set(frames.tolist()) - train_frames)
    if leaked:
        raise InputError(f"{scans_path}: frames {leaked[:5]} are not training frames of "
                         f"{splits_path}; SyNoRiM must train on training frames only")
    if frames.max(initial=-1) >= len(garment.vertices):
        raise InputError(f"{scans_path}: frame {frames.max()} is beyond the "
                         f"{len(garment.vertices)} frames of {normalized_dir}")
    mean = garment.template.vertices
    return TrainingData(mean=mean, faces=garment.template.faces,
                        gt=np.asarray(garment.vertices[frames]), points=list(points),
                        normals=list(normals), frames=frames)


def load_mean(normalized_dir: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    from clothreg.template import Template

    path = Path(normalized_dir) / "template.obj"
    if not path.is_file():
        raise InputError(f"{normalized_dir}: missing template.obj (normalise first)")
    template = Template.from_obj(path)
    return template.vertices, template.faces


def load_coarse(path: str | os.PathLike[str], frames: np.ndarray) -> np.ndarray:
    """Coarse targets [N, V, 3] of the given frames from ``coarse/<method>/<garment>/test.npz``."""
    data = load_npz(path, "coarse targets")
    with reading(path, "coarse targets"):
        stored = {int(f): i for i, f in enumerate(data["frames"])}
        missing = [int(f) for f in frames if int(f) not in stored]
        if missing:
            raise InputError(f"{path}: no coarse targets for frame {missing[0]}")
        return data["targets"][[stored[int(f)] for f in frames]]
