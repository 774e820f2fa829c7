"""Train / test splits of a garment's frames (paper, supplementary "Dataset").

* extrapolation: the rare clip(s): frames whose ``extrapolation`` column is True, or
  whose clip is listed in the config; with ``extrapolation_stride`` n > 1 only every n-th
  of them (in frame order), the others are ``unused``;
* interpolation: every ``stride``-th frame (20 in the paper) of the remaining, ordinary
  frames, counted over the whole sequence in frame order (the paper samples it
  "uniformly from the entire sequence"): positions ``offset, offset + stride, ...``;
* validation_interpolation: every ``stride``-th ordinary frame at a second offset
  (``validation_offset``, by default half a stride after ``offset``), disjoint from the
  interpolation test frames;
* validation_extrapolation: a second rare clip (frames whose ``validation`` column is
  True, or whose clip is listed), simulated like the rare test clip but different;
* train: the rest;
* unused: rare-clip frames left out by ``extrapolation_stride``, and with ``subjects``
  every frame of the other subjects (those of the cross-subject study only): in no set,
  trained on by nothing;
* capture: frames whose ``capture`` column is True: real frames of the garment (a
  garment's ``test_frames``, Procrustes-aligned to its mean shape by the normalize
  stage). When a garment has them they are its only test set: the simulated frames keep
  their validation sets and every other simulated frame is a training frame;
* train also holds every frame whose ``training_capture`` column is True: registered real
  frames joining a simulated garment's training set (its ``train_frames``). They are in
  no validation or test set, whatever their clip or subject, and do not shift the
  ``stride`` positions of the simulated frames.

The validation sets are held out of every training and are the only frames on which
settings are chosen; the test sets are evaluated once with the chosen settings.

Cross-subject folds (supplementary "Cross-subject generalization"): one fold per
subject; fold k trains on *all* frames of the other subjects and validates on every
``stride``-th frame of subject k. :func:`fold_splits` makes a fold's table a split table
like a garment's (its held-out frames the test set), so that every stage runs on a fold.

Pure functions on a frames table; :func:`write_splits` is the stage that reads and writes.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import pandas as pd

from clothreg.atomic import save_parquet
from clothreg.config import Range, Settings
from clothreg.errors import ConfigError, InputError
from clothreg.io.read import read_parquet

CAPTURE = "capture"  # the frames-table column and the split of a garment's real test frames
TRAINING_CAPTURE = "training_capture"  # the frames-table column of its real training frames
TEST_SPLITS = ("interpolation", "extrapolation", CAPTURE)
VALIDATION_SPLITS = ("validation_interpolation", "validation_extrapolation")
UNUSED = "unused"
SPLITS = ("train", *TEST_SPLITS, *VALIDATION_SPLITS, UNUSED)
FOLD_SPLITS = ("train", "validation")


@dataclass(frozen=True)
class SplitSettings(Settings):
    """The ``splits`` config block."""

    BLOCK: ClassVar[str] = "splits"
    RANGES: ClassVar = {"stride": Range(minimum=1), "offset": Range(minimum=0),
                        "extrapolation_stride": Range(minimum=1),
                        "validation_offset": Range(minimum=-1)}

    stride: int = 20  # every stride-th ordinary frame is an interpolation test frame
    offset: int = 0  # position of the first of them (< stride)
    extrapolation_clips: tuple[str, ...] = ()  # besides frames flagged 'extrapolation'
    extrapolation_stride: int = 1  # every n-th rare frame is tested; the others 'unused'
    validation_offset: int | None = -1  # -1: half a stride after offset; None: none
    validation_clips: tuple[str, ...] = ()  # besides frames flagged 'validation'
    subjects: tuple[str, ...] = ()  # of the main sets (the others unused); empty: every one

    def check_values(self, where: str) -> None:
        if self.offset >= self.stride:
            raise ConfigError(f"{where}/offset: {self.offset} must be less than "
                              f"{where}/stride ({self.stride})")
        held = self.validation_offset
        if held is not None and held != -1 and not (held < self.stride
                                                    and held != self.offset):
            raise ConfigError(f"{where}/validation_offset: {held} must be less than "
                              f"{where}/stride and differ from {where}/offset (else "
                              "validation frames are test frames)")
        both = sorted(set(self.extrapolation_clips) & set(self.validation_clips))
        if both:
            raise ConfigError(f"{where}/validation_clips: {both[0]!r} is also an "
                              "extrapolation clip (a frame is in one set only)")


def flagged_mask(frames: pd.DataFrame, column: str, clips: Sequence[str] = ()) -> np.ndarray:
    """[F] bool: frames flagged in a bool ``column`` (e.g. ``extrapolation``) or of listed clips."""
    mask = np.zeros(len(frames), dtype=bool)
    if column in frames.columns:
        mask |= frames[column].fillna(False).to_numpy(dtype=bool)
    if clips:
        unknown = sorted(set(clips) - set(frames["clip"].astype(str)))
        if unknown:
            raise InputError(f"splits: {column} clip(s) {unknown} not in the frames table "
                             f"(clips: {sorted(set(frames['clip'].astype(str)))})")
        mask |= frames["clip"].astype(str).isin(list(clips)).to_numpy()
    return mask


def extrapolation_mask(frames: pd.DataFrame, clips: Sequence[str] = ()) -> np.ndarray:
    """[F] bool: frames of the extrapolation set (``extrapolation`` column or listed clips)."""
    return flagged_mask(frames, "extrapolation", clips)


def default_validation_offset(stride: int, offset: int) -> int | None:
    """Half a stride after the test offset; None when the stride leaves no other position."""
    return None if stride < 2 else (offset + stride // 2) % stride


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


def subject_mask(frames: pd.DataFrame, subjects: Sequence[str] = ()) -> np.ndarray:
    """[F] bool: frames of the listed subjects (every frame when none is listed)."""
    names = frames["subject"].astype(str)
    if not subjects:
        return np.ones(len(frames), dtype=bool)
    unknown = sorted(set(subjects) - set(names))
    if unknown:
        raise InputError(f"splits: subject(s) {unknown} not in the frames table "
                         f"(subjects: {sorted(set(names))})")
    return names.isin(list(subjects)).to_numpy()


def make_splits(frames: pd.DataFrame, stride: int = 20, offset: int = 0,
                extrapolation_clips: Sequence[str] = (), validation_offset: int | None = -1,
                validation_clips: Sequence[str] = (),
                extrapolation_stride: int = 1, subjects: Sequence[str] = ()) -> pd.DataFrame:
    """One row per frame: frame, clip, subject, split (one of :data:`SPLITS`).

    ``validation_offset``: -1 = :func:`default_validation_offset`, None = no
    interpolation validation frames. ``extrapolation_stride``: every n-th rare-clip frame
    is tested, the others are unused (a rare clip's neighbouring frames, 1/fps apart,
    differ little, and each test frame costs every method a registration). ``subjects``:
    the sets are drawn from these subjects' frames only, the others' are unused (the
    paper's Table 2 is one subject's; the others serve the cross-subject study).
    Frames flagged ``capture`` are the test set alone when there are any, and frames
    flagged ``training_capture`` are training frames (module docstring).
    """
    table = _sorted_frames(frames)
    real = flagged_mask(table, TRAINING_CAPTURE)
    marked = real & (flagged_mask(table, CAPTURE) | flagged_mask(table, "extrapolation")
                     | flagged_mask(table, "validation"))
    if marked.any():
        first = table[marked].iloc[0]
        raise InputError(f"splits: {int(marked.sum())} training_capture frame(s) are also "
                         "marked capture, extrapolation or validation, e.g. frame "
                         f"{int(first['frame'])} ({first.get('source', 'no source')}); "
                         "train_frames are training frames only")
    simulated = simulated_splits(table[~real].reset_index(drop=True), stride, offset,
                                 extrapolation_clips, validation_offset, validation_clips,
                                 extrapolation_stride, subjects)
    rows = pd.concat([simulated, split_rows(table[real], "train")], ignore_index=True)
    return rows.sort_values("frame", kind="stable").reset_index(drop=True)


def split_rows(table: pd.DataFrame, split: np.ndarray | str) -> pd.DataFrame:
    """The split table's rows (frame, clip, subject, split) of ``table``'s frames."""
    return pd.DataFrame({"frame": table["frame"].to_numpy(dtype=np.int64),
                         "clip": table["clip"].astype(str).to_numpy(dtype=str),
                         "subject": table["subject"].astype(str).to_numpy(dtype=str),
                         "split": np.broadcast_to(np.asarray(split, dtype=object),
                                                  (len(table),)).astype(str)})


def simulated_splits(table: pd.DataFrame, stride: int, offset: int,
                     extrapolation_clips: Sequence[str], validation_offset: int | None,
                     validation_clips: Sequence[str], extrapolation_stride: int,
                     subjects: Sequence[str]) -> pd.DataFrame:
    """:func:`make_splits` of the frames that are not real training frames (sorted)."""
    captured = flagged_mask(table, CAPTURE)
    others = ~subject_mask(table, subjects) & ~captured
    extra = extrapolation_mask(table, extrapolation_clips) & ~others
    held = flagged_mask(table, "validation", validation_clips) & ~others
    if (extra & held).any():
        raise InputError("splits: some frames are marked both extrapolation and validation")
    if (captured & (extra | held)).any():
        raise InputError("splits: some capture frames are also marked extrapolation or "
                         "validation")
    if validation_offset == -1:
        validation_offset = default_validation_offset(stride, offset)
    if validation_offset == offset:
        raise InputError(f"splits: validation_offset must differ from offset ({offset}), "
                         "or the validation frames would be the test frames")
    split = np.full(len(table), "train", dtype=object)
    if extrapolation_stride < 1:
        raise InputError(f"splits: extrapolation_stride must be >= 1 (got {extrapolation_stride})")
    split[held] = "validation_extrapolation"
    split[others] = UNUSED
    ordinary = np.flatnonzero(~extra & ~held & ~captured & ~others)
    if captured.any():  # real test frames: the simulated test sets become training frames
        split[captured] = CAPTURE
    else:
        rare = np.flatnonzero(extra)
        split[rare] = UNUSED
        split[rare[every_nth(len(rare), extrapolation_stride, 0)]] = "extrapolation"
        split[ordinary[every_nth(len(ordinary), stride, offset)]] = "interpolation"
    if validation_offset is not None:
        chosen = ordinary[every_nth(len(ordinary), stride, validation_offset)]
        split[chosen] = "validation_interpolation"
    return split_rows(table, split)


def cross_subject_folds(frames: pd.DataFrame, stride: int = 20,
                        offset: int = 0) -> pd.DataFrame:
    """Rows (frame, subject, fold, split): fold k validates on subject k (sorted names).

    A frame appears in several folds (train in every fold but its subject's); frames of
    the validation subject that are not every ``stride``-th are in no set of that fold.
    Fewer than two subjects: no folds (an empty table with the same columns). Real frames
    (capture and training_capture) are in no fold: the study is across simulated bodies.
    """
    table = _sorted_frames(frames)
    table = table[~flagged_mask(table, CAPTURE) & ~flagged_mask(table, TRAINING_CAPTURE)]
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


def fold_splits(folds: pd.DataFrame, fold: int) -> pd.DataFrame:
    """Fold ``fold`` of :func:`cross_subject_folds` as a split table (frame, subject,
    split): its training frames ``train``, its held-out subject's frames the test set
    (``interpolation``: the motions are the trained ones, the body is new)."""
    rows = folds[folds["fold"].to_numpy() == fold]
    if not len(rows):
        raise InputError(f"cross-subject folds: no fold {fold} "
                         f"(folds: {sorted(set(folds['fold'].astype(int)))})")
    split = rows["split"].map({"train": "train", "validation": TEST_SPLITS[0]})
    table = pd.DataFrame({"frame": rows["frame"].to_numpy(dtype=np.int64),
                          "subject": rows["subject"].astype(str).to_numpy(),
                          "split": split.astype(str).to_numpy()})
    return table.sort_values("frame").reset_index(drop=True)


def frames_of(split_table: pd.DataFrame, split: str | Sequence[str]) -> np.ndarray:
    """Sorted frame numbers of one split (or of several, e.g. both test sets)."""
    names = [split] if isinstance(split, str) else list(split)
    unknown = sorted(set(names) - set(SPLITS) - set(FOLD_SPLITS))
    if unknown:
        raise ValueError(f"unknown split(s) {unknown}; expected one of {SPLITS + FOLD_SPLITS}")
    rows = split_table["split"].isin(names).to_numpy()
    return np.sort(split_table["frame"].to_numpy(dtype=np.int64)[rows])


def held_out_frames(split_table: pd.DataFrame) -> np.ndarray:
    """Every interpolation and extrapolation test frame, sorted."""
    return frames_of(split_table, TEST_SPLITS)


def validation_frames(split_table: pd.DataFrame) -> np.ndarray:
    """Every validation frame (interpolation and extrapolation), sorted."""
    return frames_of(split_table, VALIDATION_SPLITS)


def evenly_spread(frames: np.ndarray, count: int | None) -> np.ndarray:
    """At most ``count`` of ``frames`` (sorted), spread evenly; None or 0 = all of them."""
    frames = np.sort(np.asarray(frames, dtype=np.int64))
    if not count or count >= len(frames):
        return frames
    return frames[np.unique(np.round(np.linspace(0, len(frames) - 1, count)).astype(np.int64))]


def load_splits(path: str | os.PathLike[str]) -> pd.DataFrame:
    """A split table (``splits``' output: a frame and its set per row)."""
    return read_parquet(path, "split table", required=("frame", "split"))


def write_splits(frames_path: str | os.PathLike[str], out: str | os.PathLike[str],
                 cross_out: str | os.PathLike[str] | None = None,
                 settings: SplitSettings = SplitSettings()) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Stage: split table (and cross-subject folds) from a garment's ``frames.parquet``."""
    frames = read_parquet(frames_path, "frames table")
    if len(frames) == 0:
        raise InputError(f"{frames_path}: no frames")
    s = settings
    splits = make_splits(frames, s.stride, s.offset, s.extrapolation_clips,
                         s.validation_offset, s.validation_clips, s.extrapolation_stride,
                         s.subjects)
    folds = cross_subject_folds(frames, s.stride, s.offset)
    if not (splits["split"] == "train").any():
        raise InputError(f"{frames_path}: the split leaves no training frame "
                         f"({len(frames)} frames, stride {s.stride})")
    if cross_out is not None:
        save_parquet(cross_out, folds)
    save_parquet(out, splits)  # last: the table the later stages ask for (clothreg.atomic)
    return splits, folds


def frame_ranges(frames: np.ndarray) -> str:
    """Sorted frame numbers as compact ranges: 0-39, 60, 80-83."""
    frames = np.sort(np.asarray(frames, dtype=np.int64))
    if not len(frames):
        return ""
    breaks = np.flatnonzero(np.diff(frames) != 1)
    starts = np.r_[frames[0], frames[breaks + 1]]
    ends = np.r_[frames[breaks], frames[-1]]
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in zip(starts, ends, strict=True))


def splits_markdown(tables: dict[str, pd.DataFrame]) -> str:
    """Which frames are in which set, per garment: counts, clips and frame numbers."""
    lines = ["# Frames of each set", "",
             "Validation frames are held out of every training and are the only frames on "
             "which settings are chosen; the test sets are evaluated once.", "",
             "| garment | set | frames | clips | frame numbers |", "|---|---|---:|---|---|"]
    for garment, table in tables.items():
        for split in SPLITS:
            rows = table[table["split"] == split]
            if split in (UNUSED, CAPTURE) and not len(rows):
                continue
            clips = ", ".join(sorted(set(rows["clip"].astype(str)))) if "clip" in rows else ""
            numbers = frame_ranges(rows["frame"].to_numpy()) if split != "train" else \
                "the rest"
            lines.append(f"| {garment} | {split} | {len(rows)} | {clips} | {numbers} |")
    return "\n".join(lines) + "\n"
