"""``clothreg train-baseline`` and ``clothreg run-baseline`` (the paper's Table-2 rows)."""

from __future__ import annotations

import argparse
import json

from clothreg.commands.arguments import add_command, add_output_file, add_settings, add_shared
from clothreg.methods import BASELINE_MODELS


def _settings(text: str | None):
    """The ``baselines`` config block of ``--settings``."""
    from clothreg.baselines.settings import BaselinesSettings

    return BaselinesSettings.from_json(text)


def register(sub: argparse._SubParsersAction) -> None:
    train = add_command(sub, "train-baseline", run_train,
                        "train a learned baseline (pca, vae, 3dcoded)", fills_folder="out")
    train.add_argument("--method", required=True, choices=BASELINE_MODELS)
    add_shared(train, "normalized", "splits")
    train.add_argument("--uv", help="uv/<garment>/ folder of bake_uv (vae)")
    train.add_argument("--scans", help="scans/<garment>/train.npz (3dcoded)")
    train.add_argument("--out", required=True, help="model folder to write")
    add_settings(train, "baselines")
    add_shared(train, "seed", "threads", "garment")

    run = add_command(sub, "run-baseline", run_run,
                      "run one Table-2 baseline on a garment's scans")
    run.add_argument("--method", required=True)
    add_shared(run, "normalized")
    run.add_argument("--scans", required=True, help="scans/<garment>/test.npz")
    run.add_argument("--coarse", help="coarse/synorim/<garment>/test.npz (SyNoRiM's targets)")
    run.add_argument("--model", help="models/<garment>/<model>/ folder of train-baseline")
    add_output_file(run, "--out", (".npz",), "baselines/<method>/<garment>/test.npz")
    add_settings(run, "baselines")
    add_shared(run, "seed", "threads", "garment", "no-progress")


def run_train(args: argparse.Namespace) -> None:
    """Fit PCA (95 % variance) to the training frames, or train the compositional VAE on
    the UV maps, or 3D-CODED on the training scans; resumes from OUT/checkpoints/. Writes
    model.safetensors, config.json, summary.json (and losses) into OUT."""
    from clothreg.baselines.stage import train_baseline_stage

    summary = train_baseline_stage(args.method, args.normalized, args.splits, args.out,
                                   _settings(args.settings), args.seed, args.garment,
                                   uv_dir=args.uv, scans_path=args.scans, threads=args.threads)
    print(json.dumps(summary, sort_keys=True, default=str))


def run_run(args: argparse.Namespace) -> None:
    """Register every scan of a set with one baseline: lap_reg, lap_precond, arap (SyNoRiM +
    refinement), pca, vae, 3dcoded, 3dcoded_opt, or pca_kp<N> / vae_kp<N> (N ground-truth
    keypoints). Writes frames, vertices [N,V,3] and seconds to OUT."""
    from clothreg.baselines.stage import run_baseline_stage

    info = run_baseline_stage(args.method, args.normalized, args.scans, args.out,
                              _settings(args.settings), args.seed, coarse_path=args.coarse,
                              model_dir=args.model, garment=args.garment, threads=args.threads,
                              progress=not args.no_progress)
    print(json.dumps(info, sort_keys=True))
