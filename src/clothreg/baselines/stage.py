"""Stage functions of the baselines (file I/O and tracking around the pure pieces).

``train_baseline_stage``  pca | vae | 3dcoded -> models/<garment>/<model>/ (a model
                          folder of :mod:`clothreg.io.model_folder`, losses, checkpoints/)
``run_baseline_stage``    one Table-2 method on a garment's test scans ->
                          baselines/<method>/<garment>/test.npz (frames [N] in the scans'
                          order, vertices [N, V, 3] float32 mm normalised frame, seconds [N])

Methods: ``lap_reg``, ``lap_precond``, ``arap`` (SyNoRiM + refinement), ``pca``, ``vae``
(from SyNoRiM's dense targets), ``3dcoded``, ``3dcoded_opt`` (from the scan alone) and the
sparse-keypoint variants ``pca_kp<N>``, ``vae_kp<N>`` (N ground-truth vertices, the same
ones as the registration's ``ours_kp<N>``: :func:`clothreg.template.keypoint_indices`).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from clothreg import tracking
from clothreg.atomic import save_json, save_npz, save_parquet
from clothreg.baselines.settings import BaselinesSettings
from clothreg.baselines.solve import run_method
from clothreg.config import job_block
from clothreg.device import resolve_device, set_threads
from clothreg.errors import ConfigError, InputError
from clothreg.io.model_folder import (
    CHECKPOINT_FILE,
    WEIGHTS_FILE,
    fingerprint,
    save_model_folder,
)
from clothreg.methods import BASELINE_MODELS, baseline_keys, resolve

# --------------------------------------------------------------------------- training


def _train_frames(normalized_dir: str | os.PathLike[str], splits_path: str | os.PathLike[str]):
    from clothreg.dataset import load_garment
    from clothreg.splits import frames_of, load_splits

    garment = load_garment(normalized_dir)
    frames = frames_of(load_splits(splits_path), "train")
    if len(frames) == 0:
        raise InputError(f"{splits_path}: no training frames")
    return garment, frames


def train_baseline_stage(method: str, normalized_dir: str | os.PathLike[str],
                         splits_path: str | os.PathLike[str], out_dir: str | os.PathLike[str],
                         settings: BaselinesSettings, seed: int = 0,
                         garment: str | None = None, uv_dir: str | os.PathLike[str] | None = None,
                         scans_path: str | os.PathLike[str] | None = None,
                         threads: int | None = None, progress: bool = True) -> dict[str, Any]:
    """Train ``pca``, ``vae`` or ``3dcoded`` and write its model folder."""
    if method not in BASELINE_MODELS:
        raise ConfigError(f"train-baseline: method must be one of {BASELINE_MODELS}, got "
                          f"{method!r}")
    out = Path(out_dir)
    trainers = {"pca": _train_pca, "vae": _train_vae, "3dcoded": _train_coded}
    set_threads(threads)
    summary = trainers[method](normalized_dir, splits_path, out, settings, seed, garment,
                               uv_dir, scans_path, progress, time.perf_counter())
    print(f"train-baseline {method}: {summary}", file=sys.stderr)
    return summary


def write_summary(out: Path, summary: dict[str, Any], started: float) -> None:
    """summary.json, with the seconds since ``started``: written before the model folder,
    whose weights (what later stages ask for) are a job's last write."""
    summary["seconds"] = time.perf_counter() - started
    save_json(out / "summary.json", summary)


def _train_pca(normalized_dir: str | os.PathLike[str], splits_path: str | os.PathLike[str],
               out: Path, settings: BaselinesSettings, seed: int, garment: str | None,
               uv_dir: str | os.PathLike[str] | None,
               scans_path: str | os.PathLike[str] | None, progress: bool,
               started: float) -> dict[str, Any]:
    from clothreg.baselines.pca import fit_pca

    data, frames = _train_frames(normalized_dir, splits_path)
    variance = settings.pca.variance
    with tracking.start_run("train_baseline/pca", garment,
                            params={"variance": variance, "train_frames": len(frames),
                                    "seed": seed}) as mlflow:
        train = np.asarray(data.vertices[frames], dtype=np.float64)
        prior = fit_pca(train, data.template.vertices, variance, seed)
        explained = float(prior.explained_variance_ratio.sum())
        summary = {"method": "pca", "components": prior.n_components,
                   "explained_variance": explained, "train_frames": len(frames),
                   "garment": garment, "seed": seed}
        key = fingerprint(variance=variance, seed=seed,
                          data=[list(train.shape), float(train.sum())])
        write_summary(out, summary, started)
        prior.save(out, key, training={"variance": variance, **summary})
        mlflow.log_metrics({"components": prior.n_components, "explained_variance": explained})
    return summary


def _run_training(name: str, model: torch.nn.Module, config: dict[str, Any],
                  loss_fn: Callable[[torch.Generator], torch.Tensor],
                  steps: int, lr: float, checkpoint_every: int, log_every: int, seed: int,
                  key: str, out: Path, params: dict[str, Any], garment: str | None,
                  progress: bool, started: float) -> dict[str, Any]:
    """Train ``model`` (resuming), then write its model folder (``config`` rebuilds it)."""
    from clothreg.baselines.train import train_loop
    from clothreg.figures import plot_losses

    window: list[float] = []
    with tracking.start_run(f"train_baseline/{name}", garment, params=params) as mlflow:
        def log_step(step: int, loss: float) -> None:
            window.append(loss)
            if step % log_every == 0 or step == steps:
                mlflow.log_metrics({"loss": float(np.mean(window))}, step=step)
                window.clear()

        begin = time.perf_counter()
        losses, resumed = train_loop(model, loss_fn, steps, lr, seed, key,
                                     checkpoint=out / CHECKPOINT_FILE,
                                     checkpoint_every=checkpoint_every, on_step=log_step,
                                     desc=name, progress=progress)
        seconds = time.perf_counter() - begin
        save_parquet(out / "losses.parquet",
                     pd.DataFrame({"step": np.arange(1, len(losses) + 1), "loss": losses}))
        plot_losses(out / "loss.png", losses, log_every)
        window_n = max(1, log_every)
        summary = {"method": name, "steps": steps, "resumed_from": resumed,
                   "first_loss": float(np.mean(losses[:window_n])) if losses else None,
                   "final_loss": float(np.mean(losses[-window_n:])) if losses else None,
                   "train_seconds": seconds,
                   "parameters": int(sum(p.numel() for p in model.parameters())),
                   "garment": garment, "seed": seed}
        write_summary(out, summary, started)
        save_model_folder(out, name, config, model.state_dict(), key, training=summary)
        mlflow.log_metrics({k: float(v) for k, v in summary.items()
                            if isinstance(v, int | float) and not isinstance(v, bool)})
        mlflow.log_artifact(str(out / WEIGHTS_FILE))
    return summary


def _train_vae(normalized_dir: str | os.PathLike[str], splits_path: str | os.PathLike[str],
               out: Path, settings: BaselinesSettings, seed: int, garment: str | None,
               uv_dir: str | os.PathLike[str] | None,
               scans_path: str | os.PathLike[str] | None, progress: bool,
               started: float) -> dict[str, Any]:
    from clothreg.baselines.vae import build_vae, make_vae_loss
    from clothreg.io.read import load_maps
    from clothreg.prior.train import data_fingerprint
    from clothreg.uv.layout import UVLayout

    if uv_dir is None:
        raise ConfigError("train-baseline vae: --uv (the bake_uv folder) is required")
    vae = settings.vae
    layout = UVLayout.load(Path(uv_dir) / "layout.safetensors")
    maps = load_maps(Path(uv_dir) / "maps.npy", layout.resolution)
    torch.manual_seed(seed)
    model = build_vae(vae, layout.resolution).to(resolve_device(settings.device))
    key = fingerprint(settings=vae.to_dict(), seed=seed, data=data_fingerprint(maps))
    loss_fn = make_vae_loss(model, maps, layout.mask.cpu(), vae)
    params = {**vae.to_dict(), "seed": seed, "train_maps": len(maps),
              "resolution": layout.resolution}
    config = {"model": vae.model_dict(), "resolution": layout.resolution}
    layout.save(out / "layout.safetensors")
    return _run_training("vae", model, config, loss_fn, vae.steps, vae.lr,
                         vae.checkpoint_every, vae.log_every, seed, key, out, params, garment,
                         progress, started)


def _train_coded(normalized_dir: str | os.PathLike[str], splits_path: str | os.PathLike[str],
                 out: Path, settings: BaselinesSettings, seed: int, garment: str | None,
                 uv_dir: str | os.PathLike[str] | None,
                 scans_path: str | os.PathLike[str] | None, progress: bool,
                 started: float) -> dict[str, Any]:
    from clothreg.baselines.coded import build_coded, make_coded_loss
    from clothreg.scans import load_scans

    if scans_path is None:
        raise ConfigError("train-baseline 3dcoded: --scans (scans/<garment>/train.npz) is "
                          "required")
    coded = settings.coded
    data, _ = _train_frames(normalized_dir, splits_path)
    scans = load_scans(scans_path)
    if len(scans) == 0:
        raise InputError(f"{scans_path}: no training scans")
    if scans.frames.max() >= len(data.vertices):
        raise InputError(f"{scans_path}: frame {int(scans.frames.max())} is not in "
                         f"{normalized_dir}")
    truth = data.vertices[scans.frames]
    torch.manual_seed(seed)
    model = build_coded(coded, data.template.vertices).to(resolve_device(settings.device))
    key = fingerprint(settings=coded.to_dict(), seed=seed,
                      data=[list(scans.points.shape), float(np.asarray(truth, np.float64).sum())])
    loss_fn = make_coded_loss(model, scans.points, truth, coded)
    params = {**coded.to_dict(), "seed": seed, "train_scans": len(scans),
              "scale_mm": model.scale_mm}
    config = {"model": coded.model_dict(), "scale_mm": model.scale_mm}
    return _run_training("3dcoded", model, config, loss_fn, coded.steps, coded.lr,
                         coded.checkpoint_every, coded.log_every, seed, key, out, params,
                         garment, progress, started)


def run_baseline_stage(method: str, normalized_dir: str | os.PathLike[str],
                       scans_path: str | os.PathLike[str], out: str | os.PathLike[str],
                       settings: BaselinesSettings, seed: int = 0,
                       coarse_path: str | os.PathLike[str] | None = None,
                       model_dir: str | os.PathLike[str] | None = None,
                       garment: str | None = None, threads: int | None = None,
                       progress: bool = True) -> dict[str, Any]:
    """Run one method on every scan of a set; writes ``frames``, ``vertices``, ``seconds``."""
    from clothreg.coarse.data import load_coarse
    from clothreg.dataset import load_garment
    from clothreg.scans import load_scans

    spec = resolve(method, kind="baseline", where="--method")
    set_threads(threads)
    data = load_garment(normalized_dir)
    scans = load_scans(scans_path)
    frames = scans.frames
    if len(frames) and frames.max() >= len(data.vertices):
        raise InputError(f"{scans_path}: frame {int(frames.max())} is not in {normalized_dir}")
    coarse = load_coarse(coarse_path, frames) if spec.needs_coarse and coarse_path else None
    truth = np.asarray(data.vertices[frames]) if spec.keypoints else None
    vertices, seconds = run_method(method, frames, scans.points, scans.normals,
                                   data.template.vertices, data.template.faces, settings, seed,
                                   coarse=coarse, truth=truth, model_dir=model_dir,
                                   progress=progress)
    if not np.isfinite(vertices).all():
        raise InputError(f"baseline {method}: non-finite vertices (diverged optimisation)")
    save_npz(out, frames=frames, vertices=vertices, seconds=seconds)
    info = {"method": method, "frames": len(frames),
            "seconds_per_frame": float(np.mean(seconds)) if len(seconds) else 0.0}
    params = {"seed": seed, **info, **job_block(settings.to_dict(), only=baseline_keys(spec.base)),
              "threads": torch.get_num_threads()}
    with tracking.start_run(f"baseline/{method}", garment, params=params) as mlflow:
        mlflow.log_metric("seconds_per_frame", info["seconds_per_frame"])
    return info
