"""The ``bake_uv`` stage: the layout and normalised training maps of one garment."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from clothreg.atomic import atomic_path
from clothreg.errors import InputError
from clothreg.uv.layout import UVLayout, bake_maps, round_trip_errors
from clothreg.uv.previews import save_maps_png, save_mask_png
from clothreg.uv.settings import UVSettings


def bake_garment(normalized_dir: str | os.PathLike[str], splits_path: str | os.PathLike[str],
                 out_dir: str | os.PathLike[str], settings: UVSettings,
                 layout_name: str = "layout.safetensors") -> dict:
    """Stage ``bake_uv``: layout + normalised training maps of one garment.

    Reads the normalised garment folder (template = mean shape) and the split table
    (training frames = split "train"); writes into ``out_dir``: the layout,
    ``maps.npy`` (float32 [N_train, 3, R, R], row i = the i-th training frame in
    ``frames.npy``), ``frames.npy``, ``mask.png`` and ``stats.json``. Returns the
    statistics. ``settings.previews`` is :func:`preview_maps`' (a stage of its own, so that
    a change of it rebakes nothing).
    """
    import time

    from clothreg.atomic import save_json, save_npy
    from clothreg.dataset import load_garment
    from clothreg.splits import frames_of, load_splits

    out_dir = Path(out_dir)
    data = load_garment(normalized_dir)
    train = frames_of(load_splits(splits_path), "train")
    if len(train) == 0:
        raise InputError(f"{splits_path}: no training frames")
    if train.min() < 0 or train.max() >= len(data.vertices):
        raise InputError(f"{splits_path}: training frame {int(train.max())} is out of range "
                         f"for {normalized_dir} ({len(data.vertices)} frames)")
    started = time.perf_counter()
    resolution = settings.resolution
    layout = UVLayout.from_template(data.template, resolution, dilation=settings.dilation,
                                    refine=settings.refine, fit_box=settings.fit_box)
    build_s = time.perf_counter() - started
    train_vertices = data.vertices[train]
    layout.fit_scale(train_vertices)

    out_dir.mkdir(parents=True, exist_ok=True)
    # The layout and the maps, which the later stages ask for, are the last writes
    # (clothreg.atomic): the maps are committed when this block ends.
    with atomic_path(out_dir / "maps.npy") as tmp:
        maps = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32,
                                         shape=(len(train), 3, resolution, resolution))
        bake_maps(layout, train_vertices, out=maps)
        maps.flush()
        del maps
        save_npy(out_dir / "frames.npy", train.astype(np.int64))
        save_mask_png(out_dir / "mask.png", layout)
        stats = bake_stats(layout, train_vertices, build_s)
        save_json(out_dir / "stats.json", stats)
        layout.save(out_dir / layout_name)
    return stats


def preview_maps(layout_path: str | os.PathLike[str], maps_path: str | os.PathLike[str],
                 out_dir: str | os.PathLike[str], count: int) -> Path:
    """Stage ``preview_uv``: ``out_dir/maps.png``, ``count`` of the baked training maps,
    evenly spaced over ``maps.npy``. Returns its path."""
    from clothreg.io.read import load_maps

    layout = UVLayout.load(layout_path)
    maps = load_maps(maps_path, layout.resolution)
    pick = np.unique(np.linspace(0, len(maps) - 1, min(count, len(maps))).astype(int))
    out = Path(out_dir) / "maps.png"
    save_maps_png(out, layout, np.array(maps[pick]))
    return out


def bake_stats(layout: UVLayout, train_vertices: np.ndarray, build_s: float) -> dict[str, Any]:
    """stats.json: the layout's sizes and its round-trip error on up to 16 training frames."""
    check = train_vertices[np.unique(np.linspace(0, len(train_vertices) - 1,
                                                 min(16, len(train_vertices))).astype(int))]
    errors = round_trip_errors(layout, check)
    disp_rms = float(np.sqrt(((np.asarray(check, np.float64) - layout.mean_shape) ** 2)
                             .sum(-1).mean()))
    return {
        "resolution": layout.resolution, "train_frames": len(train_vertices),
        "vertices": layout.n_vertices, "wedges": layout.n_wedges,
        "mask_pixels": int(layout.mask_flat.sum()),
        "covered_pixels": int(layout.coverage_flat.sum()),
        "phi_nnz": int(layout.phi.nnz), "refine_applied": layout.settings["refine_applied"],
        "scale_mm": [float(s) for s in layout.scale_mm],
        "round_trip_mean_mm": float(errors.mean()),
        "round_trip_p99_mm": float(np.percentile(errors, 99)),
        "round_trip_max_mm": float(errors.max()),
        "displacement_rms_mm": disp_rms,
        "round_trip_mean_rel": float(errors.mean() / max(disp_rms, 1e-12)),
        "build_seconds": build_s,
    }
