"""``clothreg train-synorim``, ``clothreg infer-coarse`` and ``clothreg eval-coarse``."""

from __future__ import annotations

import argparse

from clothreg.commands.arguments import add_command, add_output_file, add_settings, add_shared


def _add_common(parser: argparse.ArgumentParser) -> None:
    add_settings(parser, "synorim")
    add_shared(parser, "threads", "seed", "garment", "no-progress")


def register(sub: argparse._SubParsersAction) -> None:
    from clothreg.methods import COARSE_METHODS

    train = add_command(sub, "train-synorim", run_train,
                        "train SyNoRiM (mean template -> scans)", fills_folder="out")
    add_shared(train, "normalized", "splits")
    train.add_argument("--scans", required=True, help="scans/<garment>/train.npz")
    train.add_argument("--out", required=True, help="output model folder")
    _add_common(train)

    infer = add_command(sub, "infer-coarse", run_infer,
                        "coarse targets for every scan of a set")
    infer.add_argument("--method", required=True, choices=COARSE_METHODS)
    add_shared(infer, "normalized")
    infer.add_argument("--scans", required=True, help="scans/<garment>/<set>.npz")
    infer.add_argument("--model", help="SyNoRiM model folder (method synorim)")
    add_output_file(infer, "--out", (".npz",), "output .npz")
    _add_common(infer)

    ev = add_command(sub, "eval-coarse", run_eval, "E_v of coarse results per split")
    add_shared(ev, "normalized")
    ev.add_argument("--splits", help="splits/<garment>.parquet")
    ev.add_argument("results", nargs="+", metavar="METHOD=NPZ", help="coarse result files")
    add_output_file(ev, "--out", (".csv",), "optional CSV of the summary", required=False)


def run_train(args: argparse.Namespace) -> None:
    """Train the pairwise SyNoRiM coarse registration between the mean template (random
    vertex subsets) and every scan of a training scan set, with ground-truth flow from the
    registered frames. Writes model.safetensors and config.json."""
    from clothreg.coarse.settings import SynorimSettings
    from clothreg.coarse.stage import train_synorim_stage

    train_synorim_stage(args.normalized, args.splits, args.scans, args.out,
                        SynorimSettings.from_json(args.settings), seed=args.seed,
                        threads=args.threads, garment=args.garment,
                        progress=not args.no_progress)


def run_infer(args: argparse.Namespace) -> None:
    """Predict a target position for every template vertex of every scan with SyNoRiM or a
    simple baseline (mean: the Procrustes-aligned mean shape; icp: rigid ICP + nearest-point
    snapping). Writes frames, targets [N,V,3] and seconds [N]."""
    from clothreg.coarse.settings import SynorimSettings
    from clothreg.coarse.stage import infer_coarse_stage

    synorim = SynorimSettings.from_json(args.settings)
    infer_coarse_stage(args.method, args.normalized, args.scans, args.out, synorim.infer,
                       model_dir=args.model, seed=args.seed, threads=args.threads,
                       garment=args.garment, progress=not args.no_progress,
                       device=synorim.device)


def run_eval(args: argparse.Namespace) -> None:
    """Mean vertex error E_v (mm) and seconds per frame of coarse results, per split
    (interpolation / extrapolation)."""
    from clothreg.atomic import save_text
    from clothreg.coarse.stage import evaluate_coarse, summarize
    from clothreg.errors import InputError

    tables = {}
    for item in args.results:
        method, sep, path = item.partition("=")
        if not sep:
            raise InputError(f"{item}: expected METHOD=PATH")
        tables[method] = evaluate_coarse(path, args.normalized, args.splits)
    summary = summarize(tables)
    print(summary.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    if args.out:
        save_text(args.out, summary.to_csv(index=False))
