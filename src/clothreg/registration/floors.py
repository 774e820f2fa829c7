"""Error floors: where a registration's error comes from.

Per test frame, each floor is the error of an idealised run that removes every source of
error but one:

* ``uv``: the ground truth through the representation alone, Ψ(Φ(V));
* ``prior``: our sampler guided at every step by the ground-truth position of every
  vertex (dense keypoints), i.e. how close the prior can get to the frame at all;
* ``coarse``: the coarse stage's own targets (SyNoRiM by default);
* ``nearest_train``: the held-out frame's distance to the nearest training frame as the
  prior sees it (decoded maps); beside the same distance of unconditional samples
  (``sample_nearest_train``, from prior-quality), it says whether samples are novel.

A method's error above the prior floor is lost to guidance; the prior floor above the
UV floor is the prior's; a coarse floor far above both limits the early stage.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from typing import Any

import numpy as np
import pandas as pd

from clothreg.io.read import read_parquet
from clothreg.metrics import frame_metrics
from clothreg.registration.pipeline import register_frames
from clothreg.registration.settings import RegistrationSettings
from clothreg.splits import TEST_SPLITS, evenly_spread, frames_of

FLOOR_COLUMNS = ["garment", "split", "floor", "frame", "E_v", "E_pt", "E_ps"]
FLOORS = ("uv", "prior", "coarse", "nearest_train", "sample_nearest_train")


def chosen_frames(splits: pd.DataFrame, per_split: int | None) -> dict[str, np.ndarray]:
    """At most ``per_split`` test frames of each split, evenly spread (None: all)."""
    return {split: evenly_spread(frames_of(splits, split), per_split) for split in TEST_SPLITS}


def uv_round_trip(layout: Any, truth: np.ndarray) -> np.ndarray:
    """Ψ(Φ(V)) of ground-truth frames [N, V, 3] (mm)."""
    import torch

    with torch.no_grad():
        return layout.to_vertices(layout.to_map(np.asarray(truth, np.float32))).cpu().numpy()


def prior_floor(prior: Any, frames: np.ndarray, truth: np.ndarray,
                settings: RegistrationSettings, seed: int) -> np.ndarray:
    """The sampler guided by every ground-truth vertex at every step: vertices [N, V, 3]."""
    empty = np.zeros((len(frames), 1, 3), np.float32)  # no scan is read
    vertices, _ = register_frames(prior, frames, empty, empty, truth, settings, seed,
                                  progress=False, targets_throughout=True)
    return vertices


def nearest_training_distance(layout: Any, truth: np.ndarray, maps: np.ndarray) -> np.ndarray:
    """[N] mean vertex distance (mm) of each frame to the closest decoded training map."""
    from clothreg.prior.quality import decoded_chunks, nearest_frame_distance

    return nearest_frame_distance(truth, decoded_chunks(layout, maps))[0]


def metric_rows(garment: str, split: str, floor: str, frames: Iterable[int],
                predictions: np.ndarray, truth: np.ndarray, faces: np.ndarray
                ) -> list[dict[str, Any]]:
    return [{"garment": garment, "split": split, "floor": floor, "frame": int(f),
             **frame_metrics(np.asarray(p, np.float64), np.asarray(t, np.float64), faces)}
            for f, p, t in zip(frames, predictions, truth, strict=True)]


def distance_rows(garment: str, split: str, floor: str, frames: Iterable[int],
                  distances: np.ndarray) -> list[dict[str, Any]]:
    return [{"garment": garment, "split": split, "floor": floor, "frame": int(f),
             "E_v": float(d), "E_pt": np.nan, "E_ps": np.nan}
            for f, d in zip(frames, distances, strict=True)]


def error_floors(prior: Any, garment: str, splits: pd.DataFrame, truth: np.ndarray,
                 faces: np.ndarray, coarse: dict[int, np.ndarray], maps: np.ndarray,
                 sample_distances: np.ndarray, settings: RegistrationSettings, seed: int,
                 per_split: int | None = None) -> pd.DataFrame:
    """One row per garment × split × floor × frame (:data:`FLOOR_COLUMNS`, mm)."""
    rows: list[dict[str, Any]] = []
    for split, frames in chosen_frames(splits, per_split).items():
        if not len(frames):
            continue
        gt = np.asarray(truth[frames], np.float32)
        rows += metric_rows(garment, split, "uv", frames, uv_round_trip(prior.layout, gt), gt,
                            faces)
        rows += metric_rows(garment, split, "prior", frames,
                            prior_floor(prior, frames, gt, settings, seed), gt, faces)
        rows += metric_rows(garment, split, "coarse", frames,
                            np.stack([coarse[int(f)] for f in frames]), gt, faces)
        rows += distance_rows(garment, split, "nearest_train", frames,
                              nearest_training_distance(prior.layout, gt, maps))
    rows += distance_rows(garment, "samples", "sample_nearest_train",
                          range(len(sample_distances)), sample_distances)
    return pd.DataFrame(rows, columns=FLOOR_COLUMNS)


def floors_stage(prior_dir: str | os.PathLike[str], splits_path: str | os.PathLike[str],
                 normalized_dir: str | os.PathLike[str], coarse_path: str | os.PathLike[str],
                 maps_path: str | os.PathLike[str], quality_path: str | os.PathLike[str],
                 settings: RegistrationSettings, seed: int, garment: str,
                 out: str | os.PathLike[str], per_split: int | None = None) -> pd.DataFrame:
    """Stage: the error floors of one garment's test frames -> ``out`` (parquet)."""
    from clothreg.atomic import save_parquet
    from clothreg.dataset import load_garment
    from clothreg.device import resolve_device
    from clothreg.evaluation import load_result
    from clothreg.io.read import load_maps
    from clothreg.prior.model import load_prior
    from clothreg.splits import load_splits

    prior = load_prior(prior_dir, device=resolve_device(settings.device)).requires_grad_(False)
    data = load_garment(normalized_dir)
    coarse_frames, coarse_vertices, _ = load_result(coarse_path)
    coarse = dict(zip(coarse_frames.tolist(), coarse_vertices, strict=True))
    quality = read_parquet(quality_path, "prior quality table",
                           required=("stitched", "nearest_train_mm"))
    samples = quality.loc[quality["stitched"], "nearest_train_mm"].to_numpy()
    table = error_floors(prior, garment, load_splits(splits_path), data.vertices,
                         data.template.faces, coarse, load_maps(maps_path, prior.resolution),
                         samples, settings, seed, per_split)
    save_parquet(out, table)
    return table


# The columns floors_summary reads of the floors tables and of the aggregate's summary.
FLOOR_COLUMNS = ("garment", "split", "floor", "E_v")
SUMMARY_COLUMNS = ("method", "garment", "split", "E_v")


def floors_summary(floors: pd.DataFrame, summary: pd.DataFrame, method: str = "ours"
                   ) -> pd.DataFrame:
    """Mean E_v of every floor per garment × split, beside ``method`` and the best other row.

    ``summary``: the aggregate stage's summary table (method, garment, split, E_v, ...).
    """
    means = (floors.groupby(["garment", "split", "floor"], sort=False)["E_v"].mean()
             .unstack("floor").reset_index())
    samples = means.loc[means["split"] == "samples"].set_index("garment")
    cells = means.loc[means["split"] != "samples"].copy()
    if "sample_nearest_train" in samples:
        cells["sample_nearest_train"] = cells["garment"].map(samples["sample_nearest_train"])
    ours = summary.loc[summary["method"] == method].set_index(["garment", "split"])["E_v"]
    others = summary.loc[summary["method"] != method]
    best = others.loc[others.groupby(["garment", "split"])["E_v"].idxmin()].set_index(
        ["garment", "split"])
    keys = list(zip(cells["garment"], cells["split"], strict=True))
    cells[method] = [ours.get(k, np.nan) for k in keys]
    cells["best_other"] = [best["method"].get(k, "") for k in keys]
    cells["best_other_E_v"] = [best["E_v"].get(k, np.nan) for k in keys]
    ordered = [c for c in FLOORS if c in cells] + [method, "best_other", "best_other_E_v"]
    return cells[["garment", "split", *ordered]].reset_index(drop=True)


def floors_markdown(table: pd.DataFrame) -> str:
    """The floors summary as a markdown table (mm)."""
    columns = list(table.columns)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in table.itertuples(index=False):
        lines.append("| " + " | ".join(f"{v:.2f}" if isinstance(v, float) else str(v)
                                       for v in row) + " |")
    return "\n".join(lines) + "\n"
