"""Stage functions of the prior (file I/O and tracking around the pure pieces).

``train_prior_stage``   maps.npy + layout -> models/<garment>/prior/ (EMA weights,
                        config.json, layout, checkpoints/, losses, loss.png, samples.png)
``sample_stage``        a prior folder -> sampled meshes (PLY) + a render grid
``quality_stage``       a prior folder -> quality.parquet / quality.json / quality.png
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from clothreg import tracking
from clothreg.atomic import atomic_dir, check_output_dir, save_json, save_parquet
from clothreg.config import job_block
from clothreg.device import resolve_device, set_threads
from clothreg.errors import InputError
from clothreg.io.model_folder import CHECKPOINT_FILE, CONFIG_FILE, WEIGHTS_FILE
from clothreg.io.read import load_maps
from clothreg.prior.model import (
    LAYOUT_FILE,
    DiffusionPrior,
    count_parameters,
    load_prior,
    save_prior,
)
from clothreg.prior.quality import (
    decoded_chunks,
    edge_length_distortion,
    nearest_frame_distance,
    seam_gaps,
    seam_vertex_wedges,
    unique_edges,
)
from clothreg.prior.settings import QUALITY_KEYS, PriorSettings
from clothreg.uv.layout import UVLayout


def train_prior_stage(layout_path: str | os.PathLike[str], maps_path: str | os.PathLike[str],
                      out_dir: str | os.PathLike[str], settings: PriorSettings, seed: int = 0,
                      garment: str | None = None, device: str | None = None,
                      threads: int | None = None) -> dict[str, Any]:
    """Train (resuming from ``out_dir/checkpoints``) and write the prior folder."""
    from clothreg.figures import plot_losses
    from clothreg.prior.train import train

    set_threads(threads or settings.threads)
    out = Path(out_dir)
    layout = UVLayout.load(layout_path)
    maps = load_maps(maps_path, layout.resolution)
    dev = resolve_device(device or settings.device)
    params = {**job_block(settings.to_dict(), leave_out=QUALITY_KEYS), "seed": seed,
              "train_maps": len(maps), "resolution": layout.resolution, "device": str(dev),
              "threads": torch.get_num_threads()}
    with tracking.start_run("train_prior", garment, params=params) as mlflow:
        start = time.perf_counter()

        def log_window(step: int, window: list[float]) -> None:
            mlflow.log_metrics({"loss": float(np.mean(window))}, step=step)

        result = train(maps, layout.mask.cpu(), settings, seed,
                       checkpoint=out / CHECKPOINT_FILE, device=dev, on_log=log_window)
        seconds = time.perf_counter() - start
        trained = result.step - (result.resumed_from or 0)
        unet = result.ema_unet(settings, layout.resolution)
        layout.save(out / LAYOUT_FILE)
        final_loss = float(np.mean(result.losses[-max(1, settings.log_every):]))
        summary = {"steps": result.step, "resumed_from": result.resumed_from,
                   "final_loss": final_loss, "parameters": count_parameters(unet),
                   "train_maps": len(maps), "seconds": seconds,
                   "steps_per_second": trained / seconds if trained else None,
                   "seed": seed, "garment": garment}
        save_parquet(out / "losses.parquet",
                     pd.DataFrame({"step": np.arange(1, len(result.losses) + 1),
                                   "loss": result.losses}))
        plot_losses(out / "loss.png", result.losses, settings.log_every)

        prior = DiffusionPrior(unet, layout, settings, dev).eval()
        grid_seconds = write_sample_grid(prior, out / "samples.png", settings.grid_samples,
                                         seed, title=f"{garment or ''} prior samples "
                                         f"(DDIM {settings.sample_steps}, stitched)")
        summary["seconds_per_sample"] = grid_seconds / max(settings.grid_samples, 1)
        # The weights and config, which the later stages read, are the job's last writes:
        # a job killed before them leaves them missing, so Snakemake reruns it even where
        # its --rerun-incomplete check misses it (jobs added behind the splits checkpoint).
        save_prior(out, unet, settings, layout.resolution, result.fingerprint, summary)
        mlflow.log_metrics({k: float(v) for k, v in summary.items()
                            if isinstance(v, int | float) and not isinstance(v, bool)})
        for name in (WEIGHTS_FILE, CONFIG_FILE, "samples.png", "loss.png"):
            mlflow.log_artifact(str(out / name))
    print(f"prior: {result.step} steps, final loss {final_loss:.4f}, "
          f"{summary['parameters']} parameters", file=sys.stderr)
    return summary


def sample_meshes(prior: Any, n: int, seed: int, stitch: bool = True,
                  steps: int | None = None, eta: float | None = None) -> tuple[np.ndarray,
                                                                               np.ndarray]:
    """(maps [n, 3, R, R], vertices [n, V, 3] mm) of ``n`` unconditional samples."""
    from clothreg.prior.sample import ddim_sample

    maps = ddim_sample(prior, n, seed=seed, steps=steps, eta=eta, stitch=stitch)
    with torch.no_grad():
        vertices = prior.layout.to_vertices(maps)
    return maps.cpu().numpy(), vertices.cpu().numpy()


def write_sample_grid(prior: Any, path: Path, n: int, seed: int, title: str = "") -> float:
    """Sample ``n`` meshes and render them; returns the sampling seconds."""
    from clothreg.prior.render import render_grid

    start = time.perf_counter()
    _, vertices = sample_meshes(prior, n, seed)
    seconds = time.perf_counter() - start
    render_grid(path, vertices, prior.layout.faces, titles=[f"sample {i}" for i in range(n)],
                reference=prior.layout.mean_shape, suptitle=title)
    return seconds


def sample_stage(prior_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str], n: int = 8,
                 seed: int = 0, steps: int | None = None, eta: float | None = None,
                 stitch: bool = True, device: str | None = None,
                 threads: int | None = None, overwrite: bool = False) -> list[Path]:
    """``clothreg sample``: a folder of ``sample_<i>.ply`` meshes and ``grid.png``, which
    appears whole (an earlier one replaced only if clothreg made it, or ``overwrite``)."""
    import trimesh

    from clothreg.prior.render import render_grid

    set_threads(threads)
    if n < 1:
        raise InputError(f"-n must be >= 1, got {n}")
    out = check_output_dir(out_dir, (prior_dir,), overwrite=overwrite)  # before any work
    prior = load_prior(prior_dir, resolve_device(device or "auto"))
    if steps:
        prior.check_sample_steps(steps, "--steps")
    _, vertices = sample_meshes(prior, n, seed, stitch=stitch, steps=steps, eta=eta)
    names = [f"sample_{i:03d}.ply" for i in range(n)]
    with atomic_dir(out, overwrite=overwrite) as tmp:
        for name, verts in zip(names, vertices, strict=True):
            trimesh.Trimesh(verts.astype(np.float64), prior.layout.faces,
                            process=False).export(tmp / name, file_type="ply")
        render_grid(tmp / "grid.png", vertices, prior.layout.faces,
                    titles=[f"sample {i}" for i in range(n)],
                    reference=prior.layout.mean_shape,
                    suptitle=f"{n} samples, DDIM {steps or prior.settings.sample_steps} steps, "
                    f"{'stitched' if stitch else 'no stitching'}")
    return [out / name for name in names]


def quality_stage(prior_dir: str | os.PathLike[str], maps_path: str | os.PathLike[str],
                  template_path: str | os.PathLike[str], out_dir: str | os.PathLike[str],
                  n: int = 16, seed: int = 0, garment: str | None = None,
                  device: str | None = None, threads: int | None = None) -> dict[str, Any]:
    """Prior-quality report of ``n`` samples with and without seam stitching.

    ``template_path``: the garment's (rest) template OBJ; its edge lengths are the
    reference of the distortion. Seam gaps use the layout's wedge reads. Distances are to the
    training maps decoded with Ψ (the training set as the prior sees it).
    """
    from clothreg.template import Template

    set_threads(threads)
    prior = load_prior(prior_dir, resolve_device(device or "auto"))
    template = Template.from_obj(template_path)
    if template.n_vertices != prior.layout.n_vertices:
        raise InputError(f"{template_path}: {template.n_vertices} vertices, the prior's "
                         f"layout has {prior.layout.n_vertices}")
    maps = load_maps(maps_path, prior.layout.resolution)
    edges = unique_edges(np.asarray(prior.layout.faces))
    table, decoded, seconds = _sample_quality(prior, template.vertices, edges, maps, n, seed)
    summary = {"garment": garment, "samples": n, "seed": seed,
               "sample_steps": prior.settings.sample_steps, "eta": prior.settings.eta,
               **_quality_summary(table),
               **_training_floor(prior.layout, maps, template.vertices, edges),
               "seconds_per_sample": seconds,
               "seam_vertices": len(seam_vertex_wedges(prior.layout.wedge_vertex))}
    out = Path(out_dir)
    save_json(out / "quality.json", summary)
    _render_quality(out / "quality.png", table, decoded, prior.layout, summary, garment)
    save_parquet(out / "quality.parquet", table)  # last: what the floors table asks for
    with tracking.start_run("prior_quality", garment, params={"samples": n, "seed": seed,
                                                              "prior": str(prior_dir)}) as mlflow:
        mlflow.log_metrics({k: float(v) for k, v in summary.items()
                            if isinstance(v, int | float) and not isinstance(v, bool)})
        mlflow.log_artifact(str(out / "quality.png"))
        mlflow.log_artifact(str(out / "quality.parquet"))
    return summary


def _sample_quality(prior: DiffusionPrior, rest_vertices: np.ndarray, edges: np.ndarray,
                    maps: np.ndarray, n: int, seed: int
                    ) -> tuple[pd.DataFrame, dict[bool, np.ndarray], float]:
    """``n`` samples with and without stitching, measured one row each; returns the table,
    the decoded vertices per stitching, and the stitched sampling seconds per sample."""
    layout = prior.layout
    rows, decoded, seconds = [], {}, {}
    for stitch in (True, False):
        start = time.perf_counter()
        sample_maps, vertices = sample_meshes(prior, n, seed, stitch=stitch)
        seconds[stitch] = (time.perf_counter() - start) / n
        decoded[stitch] = vertices
        distortion = edge_length_distortion(vertices, rest_vertices, edges)
        gaps = seam_gaps(sample_maps, layout)
        nearest, index = nearest_frame_distance(vertices, decoded_chunks(layout, maps))
        rows += [{"sample": i, "stitched": stitch,
                  "nearest_train_mm": nearest[i], "nearest_train_index": int(index[i]),
                  "edge_distortion_median": float(np.median(distortion[i])),
                  "edge_distortion_mean": float(distortion[i].mean()),
                  "edge_distortion_p95": float(np.percentile(distortion[i], 95)),
                  "seam_gap_mean_mm": float(gaps[i].mean()),
                  "seam_gap_max_mm": float(gaps[i].max())} for i in range(n)]
    return pd.DataFrame(rows), decoded, seconds[True]


def _quality_summary(table: pd.DataFrame) -> dict[str, float]:
    """The samples' medians, stitched (and the distortion and gaps unstitched)."""
    def median_of(stitched: bool, column: str) -> float:
        return float(table.loc[table.stitched == stitched, column].median())

    return {
        "nearest_train_mm_median": median_of(True, "nearest_train_mm"),
        "edge_distortion_median": median_of(True, "edge_distortion_median"),
        "edge_distortion_median_unstitched": median_of(False, "edge_distortion_median"),
        "seam_gap_mean_mm": median_of(True, "seam_gap_mean_mm"),
        "seam_gap_mean_mm_unstitched": median_of(False, "seam_gap_mean_mm"),
        "seam_gap_max_mm": median_of(True, "seam_gap_max_mm"),
        "seam_gap_max_mm_unstitched": median_of(False, "seam_gap_max_mm"),
    }


def _training_floor(layout: UVLayout, maps: np.ndarray, rest_vertices: np.ndarray,
                    edges: np.ndarray) -> dict[str, float]:
    """Up to 32 training frames through the same measures: the floor a perfect prior
    reaches."""
    index = np.linspace(0, len(maps) - 1, min(len(maps), 32)).round().astype(int)
    reference_maps = np.asarray(maps[np.unique(index)], dtype=np.float32)
    vertices = next(decoded_chunks(layout, reference_maps, chunk=len(reference_maps)))
    distortion = edge_length_distortion(vertices, rest_vertices, edges)
    return {"train_edge_distortion_median": float(np.median(np.median(distortion, axis=1))),
            "train_seam_gap_mean_mm": float(seam_gaps(reference_maps, layout).mean())}


def _render_quality(path: Path, table: pd.DataFrame, decoded: dict[bool, np.ndarray],
                    layout: UVLayout, summary: dict[str, Any], garment: str | None) -> None:
    """Up to 8 samples stitched above the same samples unstitched, titled by seam gap."""
    from clothreg.prior.render import render_grid

    shown = min(summary["samples"], 8)
    both = np.concatenate([decoded[True][:shown], decoded[False][:shown]])
    titles = [f"{'stitched' if stitch else 'unstitched'} {i}: gap {gap:.2f} mm"
              for stitch in (True, False)
              for i, gap in enumerate(table[table.stitched == stitch].seam_gap_mean_mm[:shown])]
    render_grid(path, both, layout.faces, titles=titles, cols=min(shown, 8),
                reference=layout.mean_shape,
                suptitle=f"{garment or ''}: median edge distortion "
                f"{summary['edge_distortion_median']:.1%}, nearest training frame "
                f"{summary['nearest_train_mm_median']:.1f} mm")
