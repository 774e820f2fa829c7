"""Stages: render and fuse the scans of a garment's test and training frames; noisy variants.

File I/O and orchestration only; the math is in :mod:`rig`, :mod:`render`, :mod:`fusion`.
"""

from __future__ import annotations

import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from clothreg.atomic import save_parquet
from clothreg.dataset import load_garment
from clothreg.errors import InputError
from clothreg.scans.fusion import check_mesh, fuse_depths, reestimate_normals
from clothreg.scans.noise import add_noise, noise_rng
from clothreg.scans.quality import scan_quality
from clothreg.scans.rig import build_rig, resolve_up_axis
from clothreg.scans.settings import ScanSettings
from clothreg.scans.storage import ScanSet, load_scans, save_scans
from clothreg.splits import (
    VALIDATION_SPLITS,
    evenly_spread,
    frames_of,
    held_out_frames,
    load_splits,
)

log = logging.getLogger(__name__)


@dataclass
class ScanResult:
    test: ScanSet
    train: ScanSet
    quality: pd.DataFrame
    up_axis: str
    seconds: float
    validation: ScanSet | None = None

    @property
    def frames_per_second(self) -> float:
        n = len(self.test) + len(self.train) + (len(self.validation) if self.validation else 0)
        return n / self.seconds if self.seconds > 0 else float("inf")


def frame_rng(seed: int, frame: int) -> np.random.Generator:
    """Each frame's sub-sampling has its own stream: a frame's scan does not depend on
    which other frames are scanned with it."""
    return np.random.default_rng([int(seed), int(frame)])


def border_pixels(depths: np.ndarray) -> int:
    """Seen pixels on the images' borders: more than a few = the garment is cut off."""
    seen = depths > 0
    return int(seen[:, [0, -1], :].sum() + seen[:, 1:-1, [0, -1]].sum())


SCAN_SETS = ("test", "validation", "train")


def select_frames(splits: pd.DataFrame, train_count: int | None,
                  validation_count: int | None = None) -> dict[str, np.ndarray]:
    """The frames of each scan set: every test frame, and evenly spread subsets of each
    validation split and of the training frames."""
    held = [evenly_spread(frames_of(splits, s), validation_count) for s in VALIDATION_SPLITS]
    return {"test": held_out_frames(splits), "validation": np.sort(np.concatenate(held)),
            "train": evenly_spread(frames_of(splits, "train"), train_count)}


def scan_frames(vertices: np.ndarray, faces: np.ndarray, frames: np.ndarray,
                rig_mean: np.ndarray, settings: ScanSettings, seed: int, up_axis: str,
                quality_every: int = 0, rows_of_frames: np.ndarray | None = None,
                desc: str = "scans") -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
    """Render and fuse the given frames; (points [N,P,3], normals [N,P,3], quality rows).

    ``vertices[rows_of_frames[i]]`` is frame ``frames[i]`` (default: the frame number is
    the row); frame numbers name the frame in messages and seed its sub-sampling.
    One render thread owns the OpenGL context and renders frame i+1 while this thread
    fuses frame i (OpenGL and numpy release the GIL).
    """
    from clothreg.scans.render import DepthRenderer

    rows_of_frames = frames if rows_of_frames is None else rows_of_frames
    rig = build_rig(rig_mean, settings.rig, up_axis)
    points = np.empty((len(frames), settings.points, 3), np.float32)
    normals = np.empty_like(points)
    rows: list[dict[str, Any]] = []

    def mesh(i: int) -> np.ndarray:
        frame_vertices = np.asarray(vertices[rows_of_frames[i]], dtype=np.float32)
        check_mesh(frame_vertices, faces, f"frame {int(frames[i])}")
        return frame_vertices

    if len(frames) == 0:
        return points, normals, rows
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="render") as gl:
        renderer = gl.submit(DepthRenderer, rig, settings.backend).result()
        try:
            meshes = [mesh(0)]
            pending = gl.submit(renderer.render, meshes[0], faces)
            for i, frame in enumerate(tqdm(frames, desc=desc, unit="frame", mininterval=2.0)):
                depths = pending.result()
                current = meshes.pop(0)
                if i + 1 < len(frames):
                    meshes.append(mesh(i + 1))
                    pending = gl.submit(renderer.render, meshes[-1], faces)
                where = f"frame {int(frame)}"
                points[i], normals[i] = fuse_depths(
                    depths, rig, settings.points, settings.voxel_mm, frame_rng(seed, frame),
                    settings.normal_neighbours, where, settings.normals)
                if quality_every and i % quality_every == 0:
                    rows.append({"frame": int(frame), "seen_pixels": int((depths > 0).sum()),
                                 "border_pixels": border_pixels(depths),
                                 **scan_quality(points[i], current, faces)})
        finally:
            gl.submit(renderer.close).result()
    return points, normals, rows


def synthesize_scans(normalized_dir: str | os.PathLike[str], splits_path: str | os.PathLike[str],
                     out_dir: str | os.PathLike[str], settings: ScanSettings, seed: int = 0,
                     up_axis: str | None = None, preview: bool = False) -> ScanResult:
    """Stage: ``test.npz``, ``validation.npz``, ``train.npz`` and ``quality.parquet`` under
    ``out_dir``.

    Everything is computed before anything is written: a bad frame leaves no output.
    """
    data = load_garment(normalized_dir)
    splits = load_splits(splits_path)
    known = set(data.frames["frame"].astype(int))
    unknown = sorted(set(splits["frame"].astype(int)) - known)
    if unknown:
        raise InputError(f"{splits_path}: frame {unknown[0]} is not in {normalized_dir}")
    chosen = select_frames(splits, settings.train_frames or None,
                           settings.validation_frames or None)  # 0 = all
    if len(chosen["test"]) == 0:
        raise InputError(f"{splits_path}: no interpolation or extrapolation frame to scan")
    axis, source = resolve_up_axis(up_axis or settings.rig.up_axis, data.meta)
    log.info("up axis %s (from %s)", axis, source)
    # frames.parquet maps frame numbers to rows of vertices.npy.
    row_of = pd.Series(np.arange(len(data.frames)), index=data.frames["frame"].astype(int))
    order = np.concatenate([chosen[name] for name in SCAN_SETS])
    start = time.perf_counter()
    points, normals, rows = scan_frames(
        data.vertices, data.template.faces, order, data.template.vertices, settings, seed,
        axis, settings.quality_every, rows_of_frames=row_of.loc[order].to_numpy())
    seconds = time.perf_counter() - start
    rig_arrays = build_rig(data.template.vertices, settings.rig, axis).storage_arrays()
    split_of = splits.set_index("frame")["split"]
    sets, start_row = {}, 0
    for name in SCAN_SETS:
        frames = chosen[name]
        part = slice(start_row, start_row + len(frames))
        start_row += len(frames)
        sets[name] = ScanSet(frames, points[part], normals[part],
                             {"split": split_of.loc[frames].to_numpy().astype(str),
                              "up_axis": np.array(axis), **rig_arrays})
    quality = pd.DataFrame(rows, columns=["frame", "seen_pixels", "border_pixels", "coverage",
                                          "within_1mm", "median_distance_mm", "p99_distance_mm"])
    out_dir = Path(out_dir)
    save_parquet(out_dir / "quality.parquet", quality)
    if preview:
        save_preview(out_dir / "preview.png", sets["test"], quality, Path(normalized_dir).name)
    for name in SCAN_SETS:  # last: the scan sets the later stages ask for (clothreg.atomic)
        save_scans(out_dir / f"{name}.npz", sets[name])
    return ScanResult(sets["test"], sets["train"], quality, axis, seconds, sets["validation"])


def save_preview(path: str | os.PathLike[str], scans: ScanSet, quality: pd.DataFrame,
                 title: str = "") -> None:
    """PNG of the middle test scan from three orthogonal views (for the report)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from clothreg.atomic import atomic_path

    frame = int(scans.frames[len(scans) // 2])
    points = scans.get(frame)[0]
    fig, axes = plt.subplots(1, 3, figsize=(12, 4.4))
    for ax, (i, j, k) in zip(axes, ((0, 1, 2), (0, 2, 1), (1, 2, 0)), strict=True):
        ax.scatter(points[:, i], points[:, j], c=points[:, k], s=0.3, cmap="viridis")
        ax.set_aspect("equal")
        ax.set_xlabel("xyz"[i] + " (mm)")
        ax.set_ylabel("xyz"[j] + " (mm)")
    stats = ""
    if len(quality):
        stats = (f"; coverage {quality['coverage'].median():.0%}, "
                 f"within 1 mm {quality['within_1mm'].min():.1%}")
    fig.suptitle(f"{title} frame {frame}: {scans.num_points} points{stats}")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)


def make_noisy_scans(scans_path: str | os.PathLike[str], out: str | os.PathLike[str],
                     kind: str, level: float, seed: int = 0, garment: str = "",
                     renormalize: bool = True, normal_neighbours: int = 16) -> ScanSet:
    """Stage: a noisy variant of a scan set (positions perturbed; normals re-estimated
    from the noisy points, as a capture system would, oriented like the clean ones)."""
    clean = load_scans(scans_path)
    rng = noise_rng(seed, garment, kind, level)
    points = add_noise(clean.points, kind, level, rng)
    normals = clean.normals
    if renormalize and level > 0:
        normals = np.stack([reestimate_normals(p, n, normal_neighbours)
                            for p, n in zip(points, clean.normals, strict=True)])
    noisy = clean.with_points(points, normals, noise=np.array(kind),
                              noise_level=np.array(float(level)),
                              noise_sample_std=np.array(float((points - clean.points).std())))
    save_scans(out, noisy)
    return noisy
