"""The clothreg dataset format: one folder per garment.

``template.obj``    template mesh with per-corner UVs (UV wedges kept)
``vertices.npy``    float32 [frames, V, 3], millimetres, in the template's vertex order
``frames.parquet``  one row per frame: frame, clip, subject, source (+ optional extrapolation)
``meta.json``       units, source, garment name, counts
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from clothreg.atomic import atomic_dir, save_json, save_npy, save_parquet
from clothreg.errors import InputError
from clothreg.io.read import load_npy, read_json, read_parquet
from clothreg.template import Template

FORMAT_VERSION = 1
FRAME_COLUMNS = ("frame", "clip", "subject", "source")


@dataclass(eq=False)
class GarmentData:
    template: Template
    vertices: np.ndarray  # float32 [frames, V, 3], mm
    frames: pd.DataFrame
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        validate_frames(self.vertices, self.frames, self.template, where="dataset")


def validate_frames(vertices: np.ndarray, frames: pd.DataFrame, template: Template,
                    where: str) -> None:
    """Check the invariants of the format; raise :class:`InputError` naming ``where``."""
    if vertices.ndim != 3 or vertices.shape[1:] != (template.n_vertices, 3):
        raise InputError(f"{where}: vertices have shape {vertices.shape}, expected "
                         f"[frames, {template.n_vertices}, 3]")
    if len(frames) != len(vertices):
        raise InputError(f"{where}: {len(frames)} frame rows for {len(vertices)} frames")
    missing = [c for c in FRAME_COLUMNS if c not in frames.columns]
    if missing:
        raise InputError(f"{where}: frames table lacks columns {missing}")
    if not np.isfinite(vertices).all():
        raise InputError(f"{where}: vertices contain NaN or inf")


def load_garment(folder: str | os.PathLike[str]) -> GarmentData:
    """Read a garment folder in the dataset format."""
    folder = Path(folder)
    for name in ("template.obj", "vertices.npy", "frames.parquet", "meta.json"):
        if not (folder / name).is_file():
            raise InputError(f"{folder}: missing {name} (not a clothreg dataset folder)")
    meta = read_json(folder / "meta.json", "dataset meta")
    if not isinstance(meta, dict):
        raise InputError(f"{folder / 'meta.json'}: must hold a JSON object")
    template = Template.from_obj(folder / "template.obj")
    vertices = load_npy(folder / "vertices.npy", "vertices", mmap_mode="r")
    frames = read_parquet(folder / "frames.parquet", "frames table")
    try:
        return GarmentData(template=template, vertices=vertices, frames=frames, meta=meta)
    except InputError as exc:  # the checks of the format name "dataset": say which
        raise InputError(f"{folder}: {exc}") from None


def write_garment(folder: str | os.PathLike[str], data: GarmentData,
                  extra: dict[str, np.ndarray] | None = None, overwrite: bool = False) -> None:
    """Write a garment folder atomically: it appears complete or not at all.

    ``extra`` arrays (e.g. Procrustes transforms) are stored beside as ``<name>.npy``.
    An existing folder is replaced only if clothreg made it, or with ``overwrite``.
    """
    meta = {
        "format_version": FORMAT_VERSION,
        "units": "mm",
        "num_frames": len(data.vertices),
        "num_vertices": data.template.n_vertices,
        "num_wedges": data.template.n_wedges,
        **data.meta,
    }
    with atomic_dir(folder, overwrite=overwrite) as tmp:
        data.template.to_obj(tmp / "template.obj")
        save_npy(tmp / "vertices.npy", np.ascontiguousarray(data.vertices, dtype=np.float32))
        save_parquet(tmp / "frames.parquet", data.frames.reset_index(drop=True))
        for name, array in (extra or {}).items():
            save_npy(tmp / f"{name}.npy", array)
        save_json(tmp / "meta.json", meta)
