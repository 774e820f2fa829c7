"""The paper's studies beside Table 2, each a table of one setting against the errors.

* ``noise``: every method of the study on the clean and on each noisy scan set
  (supplementary, "Registration to noisy point cloud"); rows ``<method>@<noise>``.
* ``table3``: registration variants that differ in τ (paper Table 3).
* ``prediction``: registration variants that sample different priors (the paper's
  ε-prediction prior against an x0-prediction one, a ``prior_variants`` entry).
* ``seams``: registration with and without seam stitching, with the seams' opening: the
  distance between the positions that the UV wedges of one seam vertex read before Ψ
  merges them (per frame, in the registration shards).
* ``cross_subject``: every method on each cross-subject fold of a garment (supplementary,
  "Cross-subject generalization"); a fold is a garment of its own, ``<garment>-fold<k>``,
  trained on every subject but the k-th and tested on it; rows per fold and their mean.

The tables are long (one row per method × setting × garment × split); their markdown
is laid out like Table 2, a row per method and setting. Torch-free: the Snakefile
builds the settings at every start.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pandas as pd

from clothreg.config import Settings
from clothreg.errors import ConfigError, InputError
from clothreg.evaluation import failed_note, table2_markdown
from clothreg.io.read import load_npz
from clothreg.methods import SCAN_SET_MARK, scan_set_of

STUDIES = {"noise": "Registration errors on noisy scans", "table3": "The τ ablation (Table 3)",
           "seams": "Registration with and without seam stitching",
           "prediction": "ε- against x0-prediction priors",
           "cross_subject": "Cross-subject generalization"}  # name -> title
# The columns that name a study's setting, after the method.
SETTING_COLUMNS = {"noise": ["noise", "level_mm"], "table3": ["tau"], "seams": ["stitch"],
                   "prediction": ["prior"], "cross_subject": ["fold", "subject"]}
SEAM_COLUMNS = ["seam_gap_mean_mm", "seam_gap_max_mm"]
CLEAN = "none"  # the noise column of the clean scan set
# A cross-subject fold's garment name: <garment>-fold<k> (a garment's name has no '-').
FOLD_MARK = "-fold"
FOLD_MEAN = "mean"  # the subject column of the rows that average the folds


@dataclass(frozen=True)
class ExperimentSettings(Settings):
    """The ``experiments`` block: each study's rows and the garments it runs on."""

    BLOCK: ClassVar[str] = "experiments"

    garments: tuple[str, ...] = ()  # of every study; empty: every garment of the run
    noise: tuple[str, ...] = ()  # methods run on every noisy scan set of scans.noise
    table3: tuple[str, ...] = ()  # registration variants that differ in tau
    seams: tuple[str, ...] = ()  # registration variants with and without stitching
    prediction: tuple[str, ...] = ()  # registration variants that differ in their prior
    cross_subject: tuple[str, ...] = ()  # methods trained and tested on each subject fold
    in_all: bool = False  # build every study with the default target too


def noise_setting(method: str) -> tuple[str, str, float]:
    """(method on clean scans, noise kind or 'none', level mm) of a row's name."""
    noise = scan_set_of(method)
    if noise is None:
        return method, CLEAN, 0.0
    kind, _, level = noise.rpartition("_")
    return method.partition(SCAN_SET_MARK)[0], kind, float(level)


def fold_garment(garment: str, fold: int) -> str:
    """The garment name of a cross-subject fold (``tshirt1-fold0``)."""
    return f"{garment}{FOLD_MARK}{fold}"


def parse_fold(name: str) -> tuple[str, int | None]:
    """(base garment, fold) of a garment name; fold None for a garment that is no fold."""
    garment, mark, fold = name.partition(FOLD_MARK)
    return (garment, int(fold)) if mark and fold.isdigit() else (name, None)


def held_out_subject(split_table: pd.DataFrame, where: str = "fold") -> str:
    """The subject of a fold's test frames (a table of :func:`clothreg.splits.fold_splits`)."""
    subjects = set(split_table.loc[split_table["split"] != "train", "subject"].astype(str))
    if len(subjects) != 1:
        raise InputError(f"{where}: expected one held-out subject, found {sorted(subjects)}")
    return subjects.pop()


def with_settings(frames: pd.DataFrame, study: str, variants: Mapping[str, Any] | None = None,
                  held_out: Mapping[str, str] | None = None) -> pd.DataFrame:
    """Per-frame metrics with the study's setting columns; ``variants``: the registration
    variants' settings by name (``table3``, ``seams``); ``held_out``: each fold garment's
    held-out subject (``cross_subject``)."""
    frames = frames.copy()
    if study == "cross_subject":
        unknown = sorted(set(frames["garment"]) - set(held_out or {}))
        if unknown:
            raise InputError(f"cross_subject: no held-out subject given for {unknown[0]!r}")
        parsed = [parse_fold(g) for g in frames["garment"]]
        frames["subject"] = [held_out[g] for g in frames["garment"]]
        frames["garment"] = [p[0] for p in parsed]
        frames["fold"] = [p[1] for p in parsed]
        return frames
    if study == "noise":
        parsed = [noise_setting(m) for m in frames["method"]]
        frames["method"] = [p[0] for p in parsed]
        frames["noise"] = [p[1] for p in parsed]
        frames["level_mm"] = [p[2] for p in parsed]
        return frames
    key = SETTING_COLUMNS[study][0]  # a registration setting: tau, stitch or prior
    unknown = sorted(set(frames["method"]) - set(variants or {}))
    if unknown:
        raise ConfigError(f"{study}: {unknown[0]!r} is not a registration variant of the "
                          f"settings (has {sorted(variants or {})})")
    frames[key] = [getattr(variants[m], key) for m in frames["method"]]
    return frames


def seam_gap_frames(paths: Iterable[str | os.PathLike[str]]) -> pd.DataFrame:
    """Per-frame seam gaps of registration shards at ``<method>/<garment>/shard_<k>.npz``."""
    tables = []
    for path in paths:
        data = load_npz(path, "registration shard")
        if not set(SEAM_COLUMNS) <= set(data):
            raise InputError(f"{path}: no seam gaps (a shard of an older clothreg: rerun it)")
        tables.append(pd.DataFrame({"method": Path(path).parent.parent.name,
                                    "garment": Path(path).parent.name,
                                    "frame": np.asarray(data["frames"], dtype=np.int64),
                                    **{c: np.asarray(data[c], np.float64)
                                       for c in SEAM_COLUMNS}}))
    if not tables:
        raise InputError("seams: no registration shards given")
    return pd.concat(tables, ignore_index=True)


def summarize_study(frames: pd.DataFrame, study: str) -> pd.DataFrame:
    """Mean errors per method × setting × garment × split, rows in the given order; seam
    gaps (when present): the mean of the frames' mean gaps and the largest gap."""
    keys = ["method", *SETTING_COLUMNS[study], "garment", "split"]
    stats = {"E_v": ("E_v", "mean"), "E_pt": ("E_pt", "mean"), "E_ps": ("E_ps", "mean"),
             "failed": ("failed", "sum")}
    if "seam_gap_mean_mm" in frames:
        stats |= {"seam_gap_mean_mm": ("seam_gap_mean_mm", "mean"),
                  "seam_gap_max_mm": ("seam_gap_max_mm", "max")}
    summary = frames.groupby(keys, sort=False).agg(**stats, frames=("frame", "count"))
    summary = summary.reset_index()
    return with_fold_means(summary) if study == "cross_subject" else summary


def with_fold_means(summary: pd.DataFrame) -> pd.DataFrame:
    """The per-fold rows, then per method × garment × split the mean of its folds (each
    fold weighs the same), subject ``mean`` and no fold."""
    keys = ["method", "garment", "split"]
    means = summary.groupby(keys, sort=False).agg(
        E_v=("E_v", "mean"), E_pt=("E_pt", "mean"), E_ps=("E_ps", "mean"),
        failed=("failed", "sum"), frames=("frames", "sum"))
    means = means.reset_index().assign(fold=pd.NA, subject=FOLD_MEAN)
    table = pd.concat([summary, means[summary.columns]], ignore_index=True)
    table["fold"] = table["fold"].astype("Int64")
    return table


def row_label(study: str, row: Mapping[str, Any]) -> str:
    """A table row's name: the method and its setting (``ours · gaussian 2 mm``)."""
    if study == "noise":
        setting = "clean" if row["noise"] == CLEAN else f"{row['noise']} {row['level_mm']:g} mm"
    elif study == "table3":
        setting = f"τ = {row['tau']}"
    elif study == "prediction":
        setting = row["prior"]
    elif study == "cross_subject":
        return str(row["method"])
    else:
        setting = "stitched" if row["stitch"] else "not stitched"
    return f"{row['method']} · {setting}"


def study_markdown(summary: pd.DataFrame, study: str) -> str:
    """Rows method × setting; per garment and test split E_v (bold: the column's best; the
    count of failed fits beside it), E_pt/E_ps and, for the seams, the seam gap mean/max
    (mm); the failed-fit rule below when a fit failed."""
    labelled = summary.assign(method=[row_label(study, row)
                                      for row in summary.to_dict("records")])
    if study == "cross_subject":  # a column per held-out subject, then their mean
        labelled["garment"] = labelled["garment"] + " · " + labelled["subject"]
    pairs = {"seam gap mean/max": tuple(SEAM_COLUMNS)} if SEAM_COLUMNS[0] in summary else {}
    return table2_markdown(labelled, pairs=pairs) + failed_note(summary)


def plot_layout(summary: pd.DataFrame, study: str) -> tuple[pd.DataFrame, dict[str, Any]]:
    """The rows and axes of a study's E_v plot (:func:`clothreg.figures.setting_plot`):
    noise level per noise kind (the clean rows at 0 mm in each), τ, or stitching."""
    if study == "noise":
        clean = summary[summary["noise"] == CLEAN]
        kinds = [k for k in dict.fromkeys(summary["noise"]) if k != CLEAN] or [CLEAN]
        rows = pd.concat([pd.concat([clean, summary[summary["noise"] == k]]).assign(noise=k)
                          for k in kinds], ignore_index=True)
        return rows, {"x": "level_mm", "lines": ["method", "garment", "split"],
                      "panels": "noise", "xlabel": "noise level (σ or b, mm)"}
    if study == "table3":
        return summary, {"x": "tau", "lines": ["garment", "split"], "xlabel": "τ"}
    if study == "prediction":
        return summary, {"x": "prior", "lines": ["garment", "split"], "xlabel": "prior"}
    if study == "cross_subject":
        return summary[summary["subject"] != FOLD_MEAN], {
            "x": "subject", "lines": ["method", "garment"], "xlabel": "held-out subject"}
    return summary.assign(stitch=summary["stitch"].map({True: "stitched", False: "not stitched"})
                          ), {"x": "stitch", "lines": ["garment", "split"], "xlabel": ""}
