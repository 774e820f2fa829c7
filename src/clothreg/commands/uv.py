"""``clothreg bake-uv``: the UV layout and normalised training maps of a garment."""

from __future__ import annotations

import argparse

from clothreg import tracking
from clothreg.commands.arguments import add_command, add_settings, add_shared


def register(sub: argparse._SubParsersAction) -> None:
    bake = add_command(sub, "bake-uv", run_bake, "bake a garment's training frames into UV maps",
                       fills_folder="out")
    bake.add_argument("--data", required=True, help="normalised garment folder")
    bake.add_argument("--splits", required=True, help="split table (training frames)")
    bake.add_argument("--out", required=True, help="output folder")
    add_settings(bake, "uv", "resolution R, dilation, refine: none, exact, lsq, smooth or auto, "
                 "fit_box, previews")
    add_shared(bake, "threads", "garment")


def run_bake(args: argparse.Namespace) -> None:
    """Build the UV layout (Φ, Ψ, mask, per-channel scale) of the normalised template (the
    mean shape) and bake every training frame into a normalised displacement map. Writes the
    layout, maps.npy [N, 3, R, R], frames.npy, mask.png, maps.png and stats.json into OUT."""
    import torch

    from clothreg.uv.settings import UVSettings
    from clothreg.uv.stage import bake_garment

    settings = UVSettings.from_json(args.settings)
    if args.threads:
        torch.set_num_threads(args.threads)
    stats = bake_garment(args.data, args.splits, args.out, settings)
    params = {"data": args.data, "splits": args.splits, "out": args.out,
              "threads": args.threads, **settings.to_dict()}
    with tracking.start_run("bake_uv", args.garment, params=params) as mlflow:
        mlflow.log_metrics({k: float(v) for k, v in stats.items()
                            if isinstance(v, (int, float)) and not isinstance(v, bool)})
        mlflow.log_param("refine_applied", stats["refine_applied"])
    print(stats)
