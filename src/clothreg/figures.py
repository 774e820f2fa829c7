"""Pictures for the report: the paper's error plot and error-coloured renders.

Drawn with matplotlib (no GL context needed, so the report builds anywhere).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from clothreg.atomic import atomic_path

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.axes3d import Axes3D

ERROR_RANGE_MM = 50.0  # the paper's colour scale: 0 mm .. > 50 mm
SPLIT_MARKERS = {"interpolation": "o", "extrapolation": "^"}
MAX_SHOWN_POINTS = 4000  # of a scan, in the renders (more only paints the panel black)


def spread_frames(frames: Iterable[int], count: int) -> list[int]:
    """``count`` frames evenly spread over a set (centres of equal parts), so a rare clip is
    shown mid-motion rather than by its first frames, which are near the rest pose."""
    ordered = sorted({int(f) for f in frames})
    if count >= len(ordered):
        return ordered
    return [ordered[int((k + 0.5) * len(ordered) / count)] for k in range(count)]


def method_colour(index: int) -> tuple[float, float, float, float]:
    """One distinct colour per method for up to 20: tab20's dark shades, then its light ones
    (sampling tab10 evenly gives two methods one colour beyond ten)."""
    return plt.cm.tab20((2 * index) % 20 + (index // 10) % 2)


FLOOR_LABELS = {"uv": "UV round trip", "prior": "prior (GT-guided)",
                "coarse": "coarse (SyNoRiM)", "nearest_train": "nearest training frame"}


def floors_plot(table: pd.DataFrame, method: str, path: str | os.PathLike[str]) -> None:
    """Bars of each error floor beside ``method``'s and the best other row's E_v, per cell."""
    cells = [f"{g}\n{s}" for g, s in zip(table["garment"], table["split"], strict=True)]
    bars = [(FLOOR_LABELS[c], table[c]) for c in FLOOR_LABELS if c in table]
    bars += [(method, table[method]), ("best other row", table["best_other_E_v"])]
    fig, ax = plt.subplots(figsize=(1.9 * len(cells) + 2.5, 4))
    width = 0.8 / len(bars)
    x = np.arange(len(cells))
    for i, (label, values) in enumerate(bars):
        ax.bar(x + (i - (len(bars) - 1) / 2) * width, values, width, label=label,
               color=method_colour(i))
    ax.set_xticks(x, cells)
    ax.set_ylabel("E_v (mm)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.set_title("Error floors: the error left when all but one source is removed")
    _save(fig, path)


SWEEP_COLUMNS = 5  # panels per row of the sweep figure


def sweep_curves(summary: pd.DataFrame, path: str | os.PathLike[str]) -> None:
    """One panel per swept setting, a line per garment × validation split: the change of
    validation E_v from the base settings (0 at "base"), so that a 0.1 mm effect shows
    beside a 20 mm cell; the coarse stage's sweep, which has no base, in mm."""
    from clothreg.registration.tune import changes_from_base

    rows = changes_from_base(summary)
    cells = dict.fromkeys(zip(summary["garment"], summary["split"], strict=True))
    colours = {cell: method_colour(i) for i, cell in enumerate(cells)}  # same in every panel
    sweeps = list(dict.fromkeys(rows["setting"])) or ["(no sweep)"]
    n_rows = math.ceil(len(sweeps) / SWEEP_COLUMNS)
    n_cols = min(len(sweeps), SWEEP_COLUMNS)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(3.6 * n_cols, 3.2 * n_rows),
                             squeeze=False)
    for ax, setting in zip(axes.flat, sweeps, strict=False):
        _sweep_panel(ax, rows[rows["setting"] == setting], setting, colours)
    for ax in axes.flat[len(sweeps):]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle("Validation sweeps: E_v minus the base settings' (below 0 is better)")
    fig.tight_layout()
    _save(fig, path)


def _sweep_panel(ax: Axes, rows: pd.DataFrame, setting: str, colours: dict) -> None:
    absolute = rows["change"].isna().all()
    for (garment, split), line in rows.groupby(["garment", "split"], sort=False):
        label = f"{garment} {split.removeprefix('validation_')[:3]}."
        values = line["value"].astype(str).tolist()
        errors = line["E_v" if absolute else "change"].tolist()
        if not absolute:
            values, errors = ["base", *values], [0.0, *errors]
        ax.plot(values, errors, "o-", color=colours[(garment, split)], label=label)
    if not absolute:
        ax.axhline(0.0, color="k", lw=0.8)
    ax.set(title=setting, xlabel="value",
           ylabel="validation E_v (mm)" if absolute else "change of E_v (mm)")
    ax.grid(alpha=0.3)


def error_plot_points(frames: pd.DataFrame) -> pd.DataFrame:
    """The error plot's points: per garment, method and split the mean E_v and E_pt/E_ps,
    and a legend label that counts the failed fits (clothreg.registration.residuals.fit_check)."""
    means = (frames.groupby(["garment", "method", "split"], sort=False)
             .agg(E_v=("E_v", "mean"), E_pt=("E_pt", "mean"), E_ps=("E_ps", "mean"),
                  failed=("failed", "sum")).reset_index())
    flagged = [f", {k} failed" if k else "" for k in means["failed"]]
    means["label"] = [f"{m} ({s[:3]}.{f})"
                      for m, s, f in zip(means["method"], means["split"], flagged, strict=True)]
    return means


def error_plot(frames: pd.DataFrame, path: str | os.PathLike[str]) -> None:
    """E_v against E_pt/E_ps (mean of both), one point per method and split (paper Fig. 7)."""
    garments = list(dict.fromkeys(frames["garment"]))
    methods = list(dict.fromkeys(frames["method"]))
    colours = {method: method_colour(i) for i, method in enumerate(methods)}
    points = error_plot_points(frames)
    fig, axes = plt.subplots(1, len(garments), figsize=(4.5 * len(garments), 4), squeeze=False)
    for ax, garment in zip(axes[0], garments, strict=True):
        for row in points[points["garment"] == garment].itertuples():
            ax.scatter(row.E_v, (row.E_pt + row.E_ps) / 2, color=colours[row.method],
                       marker=SPLIT_MARKERS.get(row.split, "s"), s=60, label=row.label)
        ax.set(title=garment, xlabel="E_v (mm)", ylabel="(E_pt + E_ps) / 2 (mm)")
        ax.set_xlim(left=0)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.suptitle("Closer to the origin is better")
    _save(fig, path)


def _draw_mesh(ax: Axes3D, vertices: np.ndarray, faces: np.ndarray,
               values: np.ndarray | None) -> None:
    tri = vertices[faces]
    if values is None:
        # Grey Lambert shading by the face normal's angle to the view.
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
        shade = 0.35 + 0.6 * np.abs(normal[:, 1])
        colours = np.stack([shade] * 3 + [np.ones_like(shade)], axis=1)
    else:
        colours = plt.cm.jet(np.clip(values[faces].mean(1) / ERROR_RANGE_MM, 0, 1))
    ax.add_collection3d(Poly3DCollection(tri[:, :, [0, 2, 1]], facecolors=colours,
                                         edgecolor="none"))


def _frame_axes(ax: Axes3D, vertices: np.ndarray, title: str) -> None:
    lo, hi = vertices.min(0), vertices.max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[2] - half, centre[2] + half)
    ax.set_zlim(centre[1] - half, centre[1] + half)
    ax.view_init(elev=10, azim=-90)
    ax.set_box_aspect((1, 1, 1), zoom=1.5)
    ax.set_axis_off()
    ax.set_title(title, fontsize=8)


def error_renders(frames: list[int], truth: np.ndarray, faces: np.ndarray,
                  scans: dict[int, np.ndarray], results: dict[str, dict[int, np.ndarray]],
                  path: str | os.PathLike[str], up_axis: int = 1) -> None:
    """Rows of frames: input scan, ground truth, then each method coloured by its vertex
    error (0 → 50 mm, as in the paper's figures)."""
    order = [up_axis, *[a for a in range(3) if a != up_axis]]
    swap = [order[1], order[0], order[2]]  # draw with the up axis as matplotlib's z
    methods = list(results)
    cols = 2 + len(methods)
    fig = plt.figure(figsize=(2.2 * cols, 2.4 * len(frames)))
    for r, frame in enumerate(frames):
        gt = truth[frame][:, swap]
        ax = fig.add_subplot(len(frames), cols, r * cols + 1, projection="3d")
        points = scans[frame][:, swap]
        shown = np.random.default_rng(frame).permutation(len(points))[:MAX_SHOWN_POINTS]
        ax.scatter(points[shown, 0], points[shown, 2], points[shown, 1], s=0.2, c="k",
                   alpha=0.6, linewidths=0)
        _frame_axes(ax, gt, f"frame {frame}: input scan")
        ax = fig.add_subplot(len(frames), cols, r * cols + 2, projection="3d")
        _draw_mesh(ax, gt, faces, None)
        _frame_axes(ax, gt, "ground truth")
        for c, method in enumerate(methods):
            ax = fig.add_subplot(len(frames), cols, r * cols + 3 + c, projection="3d")
            verts = results[method].get(frame)
            if verts is None:
                ax.set_axis_off()
                continue
            error = np.linalg.norm(verts - truth[frame], axis=1)
            _draw_mesh(ax, verts[:, swap], faces, error)
            _frame_axes(ax, gt, f"{method}\nE_v {error.mean():.1f} mm")  # 2 lines: no overlap
    mappable = plt.cm.ScalarMappable(cmap="jet", norm=plt.Normalize(0, ERROR_RANGE_MM))
    fig.colorbar(mappable, ax=fig.axes, shrink=0.5, label="vertex error (mm)")
    _save(fig, path)


def _save(fig: Figure, path: str | os.PathLike[str]) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)


def plot_losses(path: Path, losses: list[float], window: int) -> None:
    losses_a = np.asarray(losses, dtype=np.float64)
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot(np.arange(1, len(losses_a) + 1), losses_a, lw=0.5, alpha=0.4, label="step")
    if len(losses_a) >= window > 1:
        smooth = np.convolve(losses_a, np.ones(window) / window, mode="valid")
        ax.plot(np.arange(window, len(losses_a) + 1), smooth, lw=1.2, label=f"mean of {window}")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("masked MSE")
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def setting_plot(summary: pd.DataFrame, path: str | os.PathLike[str], x: str,
                 lines: list[str], panels: str | None = None, xlabel: str = "",
                 title: str = "") -> None:
    """E_v against one setting ``x`` (numbers, or labels in order of appearance): a line
    per combination of the ``lines`` columns, a panel per value of ``panels``."""
    groups = list(summary.groupby(panels, sort=False)) if panels else [("", summary)]
    fig, axes = plt.subplots(1, len(groups), figsize=(4.5 * len(groups) + 1.5, 3.6),
                             squeeze=False)
    for ax, (name, part) in zip(axes[0], groups, strict=True):
        for i, (key, line) in enumerate(part.groupby(lines, sort=False)):
            if pd.api.types.is_numeric_dtype(line[x]):
                line = line.sort_values(x)
            ax.plot(line[x], line["E_v"], "o-", color=method_colour(i),
                    label=" ".join(map(str, key)))
        ax.set(title=str(name), xlabel=xlabel, ylabel="E_v (mm)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.suptitle(title)
    _save(fig, path)
