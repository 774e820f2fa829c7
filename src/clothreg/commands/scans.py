"""``clothreg splits``, ``clothreg scans`` and ``clothreg noise``."""

from __future__ import annotations

import argparse
import json

from clothreg import tracking
from clothreg.commands.arguments import (
    NONNEGATIVE,
    NONNEGATIVE_INT,
    add_command,
    add_output_file,
    add_settings,
    add_shared,
    vars_of,
)


def register(sub: argparse._SubParsersAction) -> None:
    splits = add_command(sub, "splits", run_splits, "train / validation / test split tables")
    splits.add_argument("--frames", required=True, help="the garment's frames.parquet")
    add_output_file(splits, "--out", (".parquet",), "output split table (.parquet)")
    add_output_file(splits, "--cross-out", (".parquet",), "output cross-subject folds (.parquet)",
                    required=False)
    add_settings(splits, "splits", "stride, offset, extrapolation_clips, extrapolation_stride, "
                 "validation_offset: -1 = half a stride after offset, null = none, "
                 "validation_clips")
    add_shared(splits, "garment")

    fold = add_command(sub, "fold-splits", run_fold_splits,
                       "one cross-subject fold as a split table (its held-out frames the test set)")
    fold.add_argument("--folds", required=True, help="splits/<garment>_cross_subject.parquet")
    fold.add_argument("--fold", required=True, type=NONNEGATIVE_INT,
                      help="fold number k (subject k held out)")
    add_output_file(fold, "--out", (".parquet",), "output split table (.parquet)")

    table = add_command(sub, "splits-table", run_splits_table,
                        "which frames are in which set (markdown)")
    table.add_argument("--splits", nargs="+", required=True, help="splits/<garment>.parquet")
    table.add_argument("--garments", nargs="+", required=True, help="in the order of the files")
    add_output_file(table, "--out", (".md",), "output markdown")

    scans = add_command(sub, "scans", run_scans,
                        "render and fuse partial scans of test/train frames",
                        fills_folder="out_dir")
    scans.add_argument("--data", required=True, help="normalised garment folder")
    scans.add_argument("--splits", required=True, help="split table of the garment")
    scans.add_argument("--out-dir", required=True, help="output folder (scans/<garment>)")
    add_settings(scans, "scans")
    scans.add_argument("--preview", action="store_true", help="also write preview.png")
    add_shared(scans, "seed", "garment")

    noise = add_command(sub, "noise", run_noise, "a noisy variant of a scan set")
    noise.add_argument("--scans", required=True, help="clean scan set (.npz)")
    add_output_file(noise, "--out", (".npz",), "output scan set (.npz)")
    noise.add_argument("--kind", required=True, choices=["gaussian", "laplace"])
    noise.add_argument("--level", required=True, type=NONNEGATIVE, help="sigma or b, mm")
    add_settings(noise, "scans", "its normal_neighbours and noise.reestimate_normals")
    noise.add_argument("--garment", default="", help="garment name (seed and tracking)")
    add_shared(noise, "seed")


def run_splits(args: argparse.Namespace) -> None:
    """Split a garment's frames: extrapolation = the rare clip(s) (frames flagged
    'extrapolation' or clips given here), validation_extrapolation = a second rare clip
    (flagged 'validation' or given here), interpolation = every STRIDE-th of the other
    frames from OFFSET, validation_interpolation = the same from VALIDATION_OFFSET, train =
    the rest; plus cross-subject folds (train on all frames of the other subjects, validate
    on every STRIDE-th frame of one)."""
    from clothreg.splits import SPLITS, SplitSettings, write_splits

    settings = SplitSettings.from_json(args.settings)
    splits, folds = write_splits(args.frames, args.out, args.cross_out, settings)
    counts = splits["split"].value_counts()
    params = {"frames": args.frames, **settings.to_dict()}
    with tracking.start_run("splits", args.garment, params=params) as mlflow:
        mlflow.log_metrics({f"frames_{name}": int(counts.get(name, 0)) for name in SPLITS}
                           | {"cross_subject_folds": int(folds["fold"].nunique())})
    print(", ".join(f"{name}: {int(counts.get(name, 0))}" for name in SPLITS))


def run_fold_splits(args: argparse.Namespace) -> None:
    from clothreg.atomic import save_parquet
    from clothreg.splits import fold_splits, load_splits

    table = fold_splits(load_splits(args.folds), args.fold)
    save_parquet(args.out, table)
    print(table["split"].value_counts().to_string())


def run_splits_table(args: argparse.Namespace) -> None:
    from clothreg.atomic import save_text
    from clothreg.errors import InputError
    from clothreg.splits import load_splits, splits_markdown

    if len(args.splits) != len(args.garments):
        raise InputError("splits-table: give one --splits file per garment")
    tables = {g: load_splits(p) for g, p in zip(args.garments, args.splits, strict=True)}
    save_text(args.out, splits_markdown(tables))


def run_scans(args: argparse.Namespace) -> None:
    """Render depth images of every test frame (and of an evenly spread subset of training
    frames) from a camera rig with pyrender, fuse them with open3d into P points with
    normals, and write test.npz, validation.npz, train.npz and quality.parquet. Nothing is
    written when a frame fails."""
    from clothreg.config import job_block
    from clothreg.scans.settings import NOISE_KEYS, ScanSettings
    from clothreg.scans.stage import synthesize_scans

    settings = ScanSettings.from_json(args.settings)
    result = synthesize_scans(args.data, args.splits, args.out_dir, settings, seed=args.seed,
                              up_axis=settings.up_axis(args.garment), preview=args.preview)
    metrics = {"test_frames": len(result.test), "train_frames": len(result.train),
               "validation_frames": len(result.validation or []),
               "seconds": result.seconds, "frames_per_second": result.frames_per_second}
    if len(result.quality):
        q = result.quality
        metrics |= {"coverage_median": float(q["coverage"].median()),
                    "coverage_min": float(q["coverage"].min()),
                    "within_1mm_min": float(q["within_1mm"].min()),
                    "p99_distance_mm_max": float(q["p99_distance_mm"].max()),
                    "border_pixels_max": int(q["border_pixels"].max())}
    params = vars_of(args) | {"settings": job_block(settings.to_dict(), leave_out=NOISE_KEYS),
                              "up_axis": result.up_axis}
    with tracking.start_run("scans", args.garment, params=params) as mlflow:
        mlflow.log_metrics(metrics)
    print(json.dumps(metrics, sort_keys=True))


def run_noise(args: argparse.Namespace) -> None:
    """Perturb scan points with seeded Gaussian (sigma) or Laplace (b) noise in mm; normals
    are re-estimated from the noisy points unless the settings' noise.reestimate_normals is
    false."""
    from clothreg.scans.settings import ScanSettings
    from clothreg.scans.stage import make_noisy_scans

    settings = ScanSettings.from_json(args.settings)
    noisy = make_noisy_scans(args.scans, args.out, args.kind, args.level, args.seed,
                             args.garment, settings.noise.reestimate_normals,
                             settings.normal_neighbours)
    with tracking.start_run("noise", args.garment or None, params=vars_of(args)) as mlflow:
        mlflow.log_metrics({"frames": len(noisy), "points": noisy.num_points,
                            "sample_std_mm": float(noisy.extra["noise_sample_std"])})
