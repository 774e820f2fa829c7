"""``clothreg train-synorim``, ``clothreg infer-coarse`` and ``clothreg eval-coarse``."""

from __future__ import annotations

import argparse


def _add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--settings", help="JSON of the `synorim` config block (any subset "
                        "of its keys; the others keep their defaults)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--garment", help="garment name for tracking")
    parser.add_argument("--no-progress", action="store_true")


def register(sub: argparse._SubParsersAction) -> None:
    from clothreg.methods import COARSE_METHODS

    train = sub.add_parser("train-synorim", help="train SyNoRiM (mean template -> scans)",
                           description="Train the pairwise SyNoRiM coarse registration between "
                           "the mean template (random vertex subsets) and every scan of a "
                           "training scan set, with ground-truth flow from the registered "
                           "frames. Writes model.safetensors and config.json.")
    train.add_argument("--normalized", required=True, help="normalised garment folder")
    train.add_argument("--splits", required=True, help="splits/<garment>.parquet")
    train.add_argument("--scans", required=True, help="scans/<garment>/train.npz")
    train.add_argument("--out", required=True, help="output model folder")
    _add_common(train)
    train.set_defaults(func=run_train)

    infer = sub.add_parser("infer-coarse", help="coarse targets for every scan of a set",
                           description="Predict a target position for every template vertex of "
                           "every scan with SyNoRiM or a simple baseline (mean: the "
                           "Procrustes-aligned mean shape; icp: rigid ICP + nearest-point "
                           "snapping). Writes frames, targets [N,V,3] and seconds [N].")
    infer.add_argument("--method", required=True, choices=COARSE_METHODS)
    infer.add_argument("--normalized", required=True, help="normalised garment folder")
    infer.add_argument("--scans", required=True, help="scans/<garment>/<set>.npz")
    infer.add_argument("--model", help="SyNoRiM model folder (method synorim)")
    infer.add_argument("--out", required=True, help="output .npz")
    _add_common(infer)
    infer.set_defaults(func=run_infer)

    ev = sub.add_parser("eval-coarse", help="E_v of coarse results per split",
                        description="Mean vertex error E_v (mm) and seconds per frame of coarse "
                        "results, per split (interpolation / extrapolation).")
    ev.add_argument("--normalized", required=True, help="normalised garment folder")
    ev.add_argument("--splits", help="splits/<garment>.parquet")
    ev.add_argument("results", nargs="+", metavar="METHOD=NPZ", help="coarse result files")
    ev.add_argument("--out", help="optional CSV of the summary")
    ev.set_defaults(func=run_eval)


def run_train(args: argparse.Namespace) -> None:
    from clothreg.coarse.settings import SynorimSettings
    from clothreg.coarse.stage import train_synorim_stage

    train_synorim_stage(args.normalized, args.splits, args.scans, args.out,
                        SynorimSettings.from_json(args.settings), seed=args.seed,
                        threads=args.threads, garment=args.garment,
                        progress=not args.no_progress)


def run_infer(args: argparse.Namespace) -> None:
    from clothreg.coarse.settings import SynorimSettings
    from clothreg.coarse.stage import infer_coarse_stage

    infer_coarse_stage(args.method, args.normalized, args.scans, args.out,
                       SynorimSettings.from_json(args.settings).infer, model_dir=args.model,
                       seed=args.seed, threads=args.threads, garment=args.garment,
                       progress=not args.no_progress)


def run_eval(args: argparse.Namespace) -> None:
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
