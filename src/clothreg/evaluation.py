"""Per-frame metrics for every method, and their aggregation into the paper's Table 2.

Every method's result (the diffusion registration, SyNoRiM, each baseline) is a file with
``frames`` [N] and per-vertex positions [N, V, 3] (``vertices``, or ``targets`` for a coarse
registration), mm, normalised frame; all are scored by :mod:`clothreg.metrics`.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pandas as pd
from tqdm import tqdm

from clothreg.config import Range, Settings
from clothreg.errors import ConfigError, InputError
from clothreg.io.read import load_npz, read_parquet, reading
from clothreg.metrics import frame_metrics
from clothreg.registration.residuals import WITHIN_MM, FitThresholds, fit_check
from clothreg.splits import TEST_SPLITS

FIT_COLUMNS = ["p2p_rms_mm", "within_5mm", "extent_ratio", "failed", "problem"]
FRAME_COLUMNS = ["method", "garment", "split", "frame", "E_v", "E_pt", "E_ps", "seconds",
                 *FIT_COLUMNS]
SPLIT_ORDER = list(TEST_SPLITS)
FIT_RULE = FitThresholds()  # the failed-fit rule of `clothreg register`, for every row


@dataclass(frozen=True)
class EvaluationSettings(Settings):
    """The ``evaluation`` block: the table's rows, and the frames of figures and floors."""

    BLOCK: ClassVar[str] = "evaluation"
    RANGES: ClassVar = {"figure_frames": Range(minimum=0), "floor_frames": Range(minimum=0)}

    methods: tuple[str, ...] = ("synorim", "ours")  # rows of the summary table, in order
    figure_frames: int = 2  # per split and garment, rendered coloured by error
    floor_frames: int = 8  # per split and garment, of the error floors; 0 = all
    floor_method: str = "ours"  # the registration variant the prior floor uses

    def check_values(self, where: str) -> None:
        if not self.methods:
            raise ConfigError(f"{where}/methods: must name at least one method")


def load_result(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frames, vertices [N,V,3], seconds [N]) of one result file."""
    data = load_npz(path, "registration result")
    with reading(path, "registration result"):
        key = "vertices" if "vertices" in data else "targets"
        if key not in data or "frames" not in data:
            raise InputError(f"{path}: not a registration result (needs frames and vertices)")
        frames = data["frames"].astype(np.int64)
        seconds = data["seconds"] if "seconds" in data else np.full(len(frames), np.nan)
        return frames, data[key].astype(np.float64), np.asarray(seconds, dtype=np.float64)


def evaluate(method: str, garment: str, results: Iterable[str | os.PathLike[str]],
             truth: np.ndarray, faces: np.ndarray, splits: pd.DataFrame,
             scan_points: Mapping[int, np.ndarray],
             thresholds: FitThresholds = FIT_RULE) -> pd.DataFrame:
    """One row per frame: E_v, E_pt, E_ps (mm) against the ground truth ``truth`` [F, V, 3],
    and the fit's residuals against the frame's scan ``scan_points[frame]`` [P, 3], flagged
    ``failed`` by the rule ``clothreg register`` applies to a user's scans: a benchmark
    mean is not reported as done over fits that obviously failed."""
    split_of = dict(zip(splits["frame"].astype(int), splits["split"], strict=True))
    rows = []
    for path in results:
        frames, vertices, seconds = load_result(path)
        for frame, verts, sec in tqdm(zip(frames, vertices, seconds, strict=True),
                                      total=len(frames), desc=f"metrics {method}/{garment}",
                                      unit="frame", leave=False):
            if int(frame) not in scan_points:
                raise InputError(f"{path}: frame {frame} has no scan to check its fit against")
            gt = np.asarray(truth[frame], dtype=np.float64)
            rows.append({"method": method, "garment": garment,
                         "split": split_of.get(int(frame), "unknown"), "frame": int(frame),
                         **frame_metrics(verts, gt, faces), "seconds": float(sec),
                         **fit_check(scan_points[int(frame)], verts, faces, thresholds)})
    table = pd.DataFrame(rows, columns=FRAME_COLUMNS)
    return table.sort_values("frame").reset_index(drop=True)


def summarize(frames: pd.DataFrame) -> pd.DataFrame:
    """Mean errors per method × garment × split (the cells of the paper's Table 2)."""
    summary = (frames.groupby(["method", "garment", "split"], sort=False)
               .agg(E_v=("E_v", "mean"), E_pt=("E_pt", "mean"), E_ps=("E_ps", "mean"),
                    seconds=("seconds", "mean"), frames=("frame", "count"),
                    failed=("failed", "sum"))
               .reset_index())
    return summary


def table2_markdown(summary: pd.DataFrame, methods: list[str] | None = None,
                    pairs: Mapping[str, tuple[str, str]] | None = None) -> str:
    """Methods × (garment, split) with ``E_v`` and ``E_pt/E_ps``, best E_v in bold;
    ``pairs``: more cells, each a heading -> two summary columns shown as ``a/b``."""
    pairs = {"E_pt/E_ps": ("E_pt", "E_ps"), **(pairs or {})}
    methods = methods or list(dict.fromkeys(summary["method"]))
    garments = list(dict.fromkeys(summary["garment"]))
    cells = summary.set_index(["method", "garment", "split"])
    columns = [(g, s) for g in garments for s in SPLIT_ORDER
               if (g, s) in set(zip(summary["garment"], summary["split"], strict=True))]
    best = {col: cells.xs(col, level=("garment", "split"))["E_v"].min() for col in columns}
    header = "| method | " + " | ".join(f"{g} {s[:3]}. {name}" for g, s in columns
                                         for name in ("E_v", *pairs)) + " |"
    lines = [header, "|---|" + "---:|" * (1 + len(pairs)) * len(columns)]
    for method in methods:
        row = [method]
        for col in columns:
            if (method, *col) not in cells.index:
                row += ["–"] * (1 + len(pairs))
                continue
            cell = cells.loc[(method, *col)]
            e_v = f"{cell['E_v']:.2f}"
            e_v = f"**{e_v}**" if np.isclose(cell["E_v"], best[col]) else e_v
            row += [e_v + failed_mark(cell),
                    *(f"{cell[a]:.2f}/{cell[b]:.2f}" for a, b in pairs.values())]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def failed_mark(cell: pd.Series) -> str:
    """`` (k failed)`` after a cell's E_v when k of its fits failed (``fit_check``)."""
    failed = int(cell.get("failed", 0))
    return f" ({failed} failed)" if failed else ""


FAILED_NOTE = ("(k failed): k of the cell's frames failed the fit rule of `clothreg register` "
               "against their clean scan (fewer than {share:.0%} of the scan points within "
               "{within:g} mm of the mesh, a point-to-plane RMS over {rms:g} mm, or a scan "
               "whose size is not {low:g}-{high:g} times the mesh's); their errors are in the "
               "mean, and `frames.parquet` names them (`failed`, `problem`).")


def failed_note(summary: pd.DataFrame, thresholds: FitThresholds = FIT_RULE) -> str:
    """The legend of :func:`failed_mark`, or nothing when no fit failed."""
    if "failed" not in summary or not summary["failed"].any():
        return ""
    low, high = thresholds.extent_ratio
    return "\n" + FAILED_NOTE.format(share=thresholds.min_within, within=WITHIN_MM,
                                     rms=thresholds.max_rms_mm, low=low, high=high) + "\n"


def read_tables(paths: Iterable[str | os.PathLike[str]]) -> pd.DataFrame:
    tables = [read_parquet(Path(p), "metrics table", required=FRAME_COLUMNS) for p in paths]
    if not tables:
        raise InputError("no per-method metrics to aggregate")
    return pd.concat(tables, ignore_index=True)[FRAME_COLUMNS]
