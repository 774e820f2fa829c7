"""File-level stages of coarse registration: train SyNoRiM, infer targets, evaluate.

Inputs are the agreed formats: the normalised garment folder, ``splits/<garment>.parquet``
(frame, split) and scan sets ``scans/<garment>/<set>.npz`` (frames, points, normals, mm,
normalised frame). Outputs: ``models/<garment>/synorim/`` and
``coarse/<method>/<garment>/<set>.npz`` with frames [N], targets [N,V,3], seconds [N].
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from clothreg import tracking
from clothreg.atomic import save_npz
from clothreg.coarse.data import load_mean, load_training_data, read_scans
from clothreg.coarse.settings import (
    INFER_KEYS,
    SIMPLE_METHOD_KEYS,
    InferSettings,
    SynorimConfig,
    SynorimSettings,
)
from clothreg.config import job_block
from clothreg.dataset import load_garment
from clothreg.device import resolve_device
from clothreg.errors import InputError
from clothreg.io.read import load_npz, reading
from clothreg.methods import COARSE_METHODS
from clothreg.splits import load_splits


def model_config(mean: np.ndarray, model: SynorimConfig) -> SynorimConfig:
    """The architecture with the normalising frame of this garment's mean shape."""
    from clothreg.coarse.train import default_frame

    center, scale = default_frame(mean)
    return replace(model, center=center, scale=scale)


def train_synorim_stage(normalized_dir: str | os.PathLike[str],
                        splits_path: str | os.PathLike[str], scans_path: str | os.PathLike[str],
                        out_dir: str | os.PathLike[str], synorim: SynorimSettings,
                        seed: int = 0, threads: int | None = None, garment: str | None = None,
                        progress: bool = True) -> list[dict]:
    """Stage: train on every scan of ``scans_path`` (on ``synorim.device``); write the
    model folder."""
    from clothreg.coarse.train import run_fingerprint, save_model, settings_dict, train
    from clothreg.io.model_folder import CHECKPOINT_FILE

    if threads:
        torch.set_num_threads(threads)
    data = load_training_data(normalized_dir, splits_path, scans_path)
    config = model_config(data.mean, synorim.model)
    settings = replace(synorim.train, seed=seed)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    device = resolve_device(synorim.device)
    params = {**job_block(synorim.to_dict(), leave_out=INFER_KEYS), "device": str(device),
              "threads": torch.get_num_threads(), "seed": seed}
    with tracking.start_run("train_synorim", garment, params=params) as mlf:
        def log(step: int, record: dict[str, float]) -> None:
            if step % 10 == 0:
                mlf.log_metrics(record, step=step)

        model, history = train(data, config, settings, checkpoint=out_dir / CHECKPOINT_FILE,
                               callback=log, progress=progress, device=device)
        seconds = time.perf_counter() - start
        mlf.log_metric("train_seconds", seconds)
    save_model(model, out_dir, run_fingerprint(data, config, settings),
               training={"train": settings_dict(settings), "seconds": seconds,
                         "training_frames": len(data.frames)})
    return history


def make_method(method: str, mean: np.ndarray, faces: np.ndarray,
                model_dir: str | os.PathLike[str] | None, infer: InferSettings, seed: int,
                device: str = "cpu") -> Callable[..., np.ndarray]:
    """A callable (points, normals, where) -> [V, 3] targets for one method (SyNoRiM's
    networks on ``device``)."""
    from clothreg.coarse import simple

    if method == "synorim":
        from clothreg.coarse.train import load_model

        if model_dir is None:
            raise InputError("--model is required for --method synorim")
        from clothreg.coarse.infer import synorim_registrar

        model = load_model(model_dir).to(resolve_device(device))
        return synorim_registrar(model, mean, faces, infer, seed)
    if method == "mean":
        return lambda points, normals, where="scan": simple.mean_shape_targets(mean)
    if method == "icp":
        def icp(points: np.ndarray, normals: np.ndarray, where: str = "scan") -> np.ndarray:
            if len(points) < 3:
                raise InputError(f"{where}: scan has {len(points)} points, ICP needs 3")
            return simple.icp_snap_targets(mean, points, infer.icp_iterations,
                                           infer.icp_trim)
        return icp
    raise InputError(f"unknown coarse method {method!r}; choose from {COARSE_METHODS}")


def infer_coarse_stage(method: str, normalized_dir: str | os.PathLike[str],
                       scans_path: str | os.PathLike[str], out_path: str | os.PathLike[str],
                       infer: InferSettings, model_dir: str | os.PathLike[str] | None = None,
                       seed: int = 0, threads: int | None = None, garment: str | None = None,
                       progress: bool = True, device: str = "cpu") -> dict[str, np.ndarray]:
    """Stage: targets for every scan of a set, written as one npz."""
    from clothreg.coarse.infer import register_scans

    if threads:
        torch.set_num_threads(threads)
    frames, points, normals = read_scans(scans_path)
    mean, faces = load_mean(normalized_dir)
    registrar = make_method(method, mean, faces, model_dir, infer, seed, device)
    targets, seconds = register_scans(registrar, frames, points, normals, progress)
    save_npz(out_path, frames=frames, targets=targets, seconds=seconds)
    # One MLflow stage per output (scan set, or tuning point): compare takes the latest
    # run of each (stage, garment), so jobs sharing a name would race each other.
    params = {"method": method, "scans": str(scans_path), "seed": seed,
              **job_block(infer.to_dict(), only=SIMPLE_METHOD_KEYS.get(method)),
              "threads": torch.get_num_threads()}
    if method == "synorim":
        params["device"] = str(resolve_device(device))
    with tracking.start_run(f"infer_coarse_{method}/{Path(out_path).stem}", garment,
                            params=params) as mlf:
        mlf.log_metrics({"frames": len(frames), "seconds_per_frame": float(seconds.mean())})
    return {"frames": frames, "targets": targets, "seconds": seconds}


def evaluate_coarse(coarse_path: str | os.PathLike[str], normalized_dir: str | os.PathLike[str],
                    splits_path: str | os.PathLike[str] | None = None) -> pd.DataFrame:
    """Per-frame E_v (mm, ``clothreg.metrics.vertex_error``) of a coarse result, with split."""
    from clothreg.metrics import vertex_error

    npz = load_npz(coarse_path, "coarse result")
    with reading(coarse_path, "coarse result"):
        frames, targets, seconds = npz["frames"], npz["targets"], npz["seconds"]
    gt = load_garment(normalized_dir).vertices
    rows = [{"frame": int(f), "E_v": vertex_error(targets[i], gt[f]),
             "seconds": float(seconds[i])} for i, f in enumerate(frames)]
    table = pd.DataFrame(rows)
    if splits_path is not None:
        split = load_splits(splits_path).set_index("frame")["split"]
        table["split"] = table["frame"].map(split)
    return table


def summarize(tables: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Mean E_v and seconds per method and split, from :func:`evaluate_coarse` tables."""
    parts = []
    for method, table in tables.items():
        by = table.groupby("split") if "split" in table.columns else table.assign(split="all")
        if "split" not in table.columns:
            by = by.groupby("split")
        summary = by[["E_v", "seconds"]].mean().reset_index()
        summary.insert(0, "method", method)
        parts.append(summary)
    return pd.concat(parts, ignore_index=True)
