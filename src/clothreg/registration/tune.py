"""Choosing the registration settings on validation frames (never on the test sets).

A sweep varies one setting at a time around a base (the ``ours`` variant): each
candidate registers the validation frames of both validation splits, and the table of
their errors is the curve a setting is read from (``docs/registration.md`` says which
curve gave which setting).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from clothreg.errors import ConfigError
from clothreg.metrics import frame_metrics
from clothreg.registration.pipeline import register_frames
from clothreg.registration.settings import RegistrationSettings
from clothreg.splits import VALIDATION_SPLITS, evenly_spread, frames_of

TUNE_COLUMNS = ["setting", "value", "split", "frame", "E_v", "E_pt", "E_ps", "seconds"]


def candidates(base: RegistrationSettings, sweep: dict[str, list[Any]]
               ) -> list[tuple[str, Any, RegistrationSettings]]:
    """(setting, value, settings): the base, then each value of each swept setting alone."""
    out = [("base", "", base)]
    known = set(RegistrationSettings.__dataclass_fields__)
    for key, values in sweep.items():
        if key not in known:
            raise ConfigError(f"tune: {key!r} is not a registration setting "
                              f"(known: {', '.join(sorted(known))})")
        out += [(key, value, base.replace(**{key: value}))
                for value in values if value != getattr(base, key)]
    return out


def validation_sets(splits: pd.DataFrame, per_split: int | None,
                    scanned: np.ndarray) -> dict[str, np.ndarray]:
    """Up to ``per_split`` frames of each validation split, among the ``scanned`` ones
    (``scans.validation_frames`` may have scanned only some of the split)."""
    return {split: evenly_spread(np.intersect1d(frames_of(splits, split), scanned), per_split)
            for split in VALIDATION_SPLITS}


def sweep_registration(prior: Any, scans: Any, coarse: dict[int, np.ndarray],
                       truth: np.ndarray, faces: np.ndarray, splits: pd.DataFrame,
                       base: RegistrationSettings, sweep: dict[str, list[Any]], seed: int,
                       per_split: int | None = None) -> pd.DataFrame:
    """One row per candidate × validation frame (:data:`TUNE_COLUMNS`)."""
    chosen = np.concatenate(list(validation_sets(splits, per_split, scans.frames).values()))
    if not len(chosen):
        raise ConfigError("tune: the split table has no validation frames")
    split_of = dict(zip(splits["frame"].astype(int), splits["split"], strict=True))
    rows_of = [scans.row(f) for f in chosen]
    targets = np.stack([coarse[int(f)] for f in chosen])
    rows = []
    for setting, value, settings in tqdm(candidates(base, sweep), desc="tune", unit="setting"):
        vertices, seconds = register_frames(prior, chosen, scans.points[rows_of],
                                            scans.normals[rows_of], targets, settings, seed,
                                            progress=False)
        for frame, verts, sec in zip(chosen, vertices, seconds, strict=True):
            gt = np.asarray(truth[frame], np.float64)
            rows.append({"setting": setting, "value": str(value), "split": split_of[int(frame)],
                         "frame": int(frame), **frame_metrics(verts.astype(np.float64), gt,
                                                              faces), "seconds": float(sec)})
    return pd.DataFrame(rows, columns=TUNE_COLUMNS)


def tune_stage(prior_dir: str | os.PathLike[str], scans_path: str | os.PathLike[str],
               coarse_path: str | os.PathLike[str], splits_path: str | os.PathLike[str],
               normalized_dir: str | os.PathLike[str], base: RegistrationSettings,
               sweep: dict[str, list[Any]], seed: int, out: str | os.PathLike[str],
               per_split: int | None = None) -> pd.DataFrame:
    """Stage: the sweep's per-frame validation errors -> ``out`` (parquet)."""
    from clothreg.atomic import save_parquet
    from clothreg.dataset import load_garment
    from clothreg.device import resolve_device
    from clothreg.evaluation import load_result
    from clothreg.prior.model import load_prior
    from clothreg.scans import load_scans
    from clothreg.splits import load_splits

    prior = load_prior(prior_dir, device=resolve_device(base.device)).requires_grad_(False)
    data = load_garment(normalized_dir)
    frames, targets, _ = load_result(coarse_path)
    table = sweep_registration(prior, load_scans(scans_path),
                               dict(zip(frames.tolist(), targets, strict=True)), data.vertices,
                               data.template.faces, load_splits(splits_path), base, sweep,
                               seed, per_split)
    save_parquet(out, table)
    return table


SWEEP_COLUMNS = ("setting", "value", "split", "E_v", "E_pt", "E_ps")  # what it averages


def sweep_summary(table: pd.DataFrame) -> pd.DataFrame:
    """Mean errors per candidate and validation split (the curves)."""
    return (table.groupby(["setting", "value", "split"], sort=False)[["E_v", "E_pt", "E_ps"]]
            .mean().reset_index())


COARSE_SETTING = "synorim.test_iterations"  # another stage's sweep: no registration base


COARSE_COLUMNS = ("method", "split", "E_v")  # of eval-coarse's table, what coarse_sweep reads


def coarse_sweep(table: pd.DataFrame) -> pd.DataFrame:
    """eval-coarse summaries of ``iterations_<k>`` results -> rows of a sweep summary."""
    rows = table[table["method"].str.startswith("iterations_")]
    return pd.DataFrame({"setting": COARSE_SETTING,
                         "value": rows["method"].str.removeprefix("iterations_"),
                         "split": rows["split"], "E_v": rows["E_v"], "E_pt": np.nan,
                         "E_ps": np.nan})


def changes_from_base(summary: pd.DataFrame) -> pd.DataFrame:
    """The candidates' rows of a sweep summary with ``change``: E_v minus the base
    settings' E_v on the same garment and split (NaN for the coarse stage's sweep, whose
    errors are SyNoRiM's own, not the registration's)."""
    base = summary[summary["setting"] == "base"].set_index(["garment", "split"])["E_v"]
    rows = summary[summary["setting"] != "base"].reset_index(drop=True)
    keys = pd.MultiIndex.from_frame(rows[["garment", "split"]])
    change = rows["E_v"].to_numpy() - base.reindex(keys).to_numpy(dtype=float)
    return rows.assign(change=np.where(rows["setting"] == COARSE_SETTING, np.nan, change))


def sweeps_markdown(summary: pd.DataFrame) -> str:
    """One table per swept setting: its values × (garment, validation split), E_v in mm."""
    parts = []
    for setting, rows in summary.groupby("setting", sort=False):
        pivot = rows.pivot_table(index="value", columns=["garment", "split"], values="E_v",
                                 sort=False)
        order = {split: i for i, split in enumerate(VALIDATION_SPLITS)}
        pivot = pivot[sorted(pivot.columns, key=lambda c: (c[0], order.get(c[1], 9)))]
        header = " | ".join(f"{g} {s.removeprefix('validation_')[:3]}." for g, s in pivot.columns)
        lines = [f"## {setting}", "", f"| value | {header} | mean |",
                 "|---|" + "---:|" * (len(pivot.columns) + 1)]
        for value, values in pivot.iterrows():
            cells = " | ".join(f"{v:.2f}" for v in values)
            lines.append(f"| {value} | {cells} | {values.mean():.2f} |")
        parts.append("\n".join(lines))
    return "# Validation sweeps (E_v, mm; validation frames only)\n\n" + "\n\n".join(parts) + "\n"
