"""Train / test splits of a garment's frames (paper, supplementary "Dataset").

* extrapolation: the rare clip(s): frames whose ``extrapolation`` column is True, or
  whose clip is listed in the config;
* interpolation: every ``stride``-th frame (20 in the paper) of the remaining, ordinary
  frames, counted over the whole sequence in frame order (the paper samples it
  "uniformly from the entire sequence"): positions ``offset, offset + stride, ...``;
* train: the rest.

Cross-subject folds (supplementary "Cross-subject generalization"): one fold per
subject; fold k trains on *all* frames of the other subjects and validates on every
``stride``-th frame of subject k.

Pure functions on a frames table; :func:`write_splits` is the stage that reads and writes.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import pandas as pd

from clothreg.atomic import save_parquet
from clothreg.errors import InputError

SPLITS = ("train", "interpolation", "extrapolation")
FOLD_SPLITS = ("train", "validation")


def extrapolation_mask(frames: pd.DataFrame, clips: Sequence[str] = ()) -> np.ndarray:
    """[F] bool: frames of the extrapolation set (``extrapolation`` column or listed clips)."""
    mask = np.zeros(len(frames), dtype=bool)
    if "extrapolation" in frames.columns:
        mask |= frames["extrapolation"].fillna(False).to_numpy(dtype=bool)
    if clips:
        unknown = sorted(set(clips) - set(frames["clip"].astype(str)))
        if unknown:
            raise InputError(f"splits: extrapolation clip(s) {unknown} not in the frames table "
                             f"(clips: {sorted(set(frames['clip'].astype(str)))})")
        mask |= frames["clip"].astype(str).isin(list(clips)).to_numpy()
    return mask


def every_nth(n: int, stride: int, offset: int) -> np.ndarray:
    """[n] bool: positions offset, offset + stride, ... of a sequence of length n."""
    if stride < 1 or not 0 <= offset < stride:
        raise InputError(f"splits: need stride >= 1 and 0 <= offset < stride "
                         f"(got stride={stride}, offset={offset})")
    return (np.arange(n) % stride) == offset


def _sorted_frames(frames: pd.DataFrame) -> pd.DataFrame:
    for column in ("frame", "clip", "subject"):
        if column not in frames.columns:
            raise InputError(f"splits: frames table lacks column '{column}'")
    if frames["frame"].duplicated().any():
        raise InputError("splits: frames table has duplicate frame numbers")
    return frames.sort_values("frame").reset_index(drop=True)


def make_splits(frames: pd.DataFrame, stride: int = 20, offset: int = 0,
                extrapolation_clips: Sequence[str] = ()) -> pd.DataFrame:
    """One row per frame: frame, clip, subject, split (train/interpolation/extrapolation)."""
    table = _sorted_frames(frames)
    extra = extrapolation_mask(table, extrapolation_clips)
    split = np.full(len(table), "train", dtype=object)
    split[extra] = "extrapolation"
    ordinary = np.flatnonzero(~extra)
    split[ordinary[every_nth(len(ordinary), stride, offset)]] = "interpolation"
    return pd.DataFrame({"frame": table["frame"].to_numpy(dtype=np.int64),
                         "clip": table["clip"].astype(str).to_numpy(),
                         "subject": table["subject"].astype(str).to_numpy(),
                         "split": split.astype(str)})


def cross_subject_folds(frames: pd.DataFrame, stride: int = 20,
                        offset: int = 0) -> pd.DataFrame:
    """Rows (frame, subject, fold, split): fold k validates on subject k (sorted names).

    A frame appears in several folds (train in every fold but its subject's); frames of
    the validation subject that are not every ``stride``-th are in no set of that fold.
    Fewer than two subjects: no folds (an empty table with the same columns).
    """
    table = _sorted_frames(frames)
    subjects = sorted(table["subject"].astype(str).unique())
    columns = {"frame": np.int64, "subject": str, "fold": np.int64, "split": str}
    if len(subjects) < 2:
        return pd.DataFrame({c: pd.Series(dtype=t) for c, t in columns.items()})
    parts = []
    subject_of = table["subject"].astype(str).to_numpy()
    for fold, held_out in enumerate(subjects):
        train = table[subject_of != held_out]
        held = table[subject_of == held_out]
        held = held[every_nth(len(held), stride, offset)]
        for split, rows in (("train", train), ("validation", held)):
            parts.append(pd.DataFrame({"frame": rows["frame"].to_numpy(dtype=np.int64),
                                       "subject": rows["subject"].astype(str).to_numpy(),
                                       "fold": np.int64(fold), "split": split}))
    return pd.concat(parts, ignore_index=True)


def frames_of(split_table: pd.DataFrame, split: str | Sequence[str]) -> np.ndarray:
    """Sorted frame numbers of one split (or of several, e.g. both test sets)."""
    names = [split] if isinstance(split, str) else list(split)
    unknown = sorted(set(names) - set(SPLITS) - set(FOLD_SPLITS))
    if unknown:
        raise ValueError(f"unknown split(s) {unknown}; expected one of {SPLITS + FOLD_SPLITS}")
    rows = split_table["split"].isin(names).to_numpy()
    return np.sort(split_table["frame"].to_numpy(dtype=np.int64)[rows])


def held_out_frames(split_table: pd.DataFrame) -> np.ndarray:
    """Every interpolation and extrapolation frame, sorted."""
    return frames_of(split_table, ("interpolation", "extrapolation"))


def evenly_spread(frames: np.ndarray, count: int | None) -> np.ndarray:
    """At most ``count`` of ``frames`` (sorted), spread evenly; None or 0 = all of them."""
    frames = np.sort(np.asarray(frames, dtype=np.int64))
    if not count or count >= len(frames):
        return frames
    return frames[np.unique(np.round(np.linspace(0, len(frames) - 1, count)).astype(np.int64))]


def load_splits(path: str | os.PathLike[str]) -> pd.DataFrame:
    try:
        table = pd.read_parquet(path)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read split table ({exc})") from exc
    for column in ("frame", "split"):
        if column not in table.columns:
            raise InputError(f"{path}: split table lacks column '{column}'")
    return table


def write_splits(frames_path: str | os.PathLike[str], out: str | os.PathLike[str],
                 cross_out: str | os.PathLike[str] | None = None, stride: int = 20,
                 offset: int = 0, extrapolation_clips: Sequence[str] = ()
                 ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Stage: split table (and cross-subject folds) from a garment's ``frames.parquet``."""
    try:
        frames = pd.read_parquet(frames_path)
    except (OSError, ValueError) as exc:
        raise InputError(f"{frames_path}: cannot read frames table ({exc})") from exc
    if len(frames) == 0:
        raise InputError(f"{frames_path}: no frames")
    splits = make_splits(frames, stride, offset, extrapolation_clips)
    folds = cross_subject_folds(frames, stride, offset)
    if not (splits["split"] == "train").any():
        raise InputError(f"{frames_path}: the split leaves no training frame "
                         f"({len(frames)} frames, stride {stride})")
    save_parquet(out, splits)
    if cross_out is not None:
        save_parquet(cross_out, folds)
    return splits, folds
