"""``clothreg bake-uv``: the UV layout and normalised training maps of a garment."""

from __future__ import annotations

import argparse

from clothreg import tracking


def register(sub: argparse._SubParsersAction) -> None:
    bake = sub.add_parser("bake-uv", help="bake a garment's training frames into UV maps",
                          description="Build the UV layout (Φ, Ψ, mask, per-channel scale) of "
                          "the normalised template (the mean shape) and bake every training "
                          "frame into a normalised displacement map. Writes the layout, "
                          "maps.npy [N, 3, R, R], frames.npy, mask.png, maps.png and stats.json "
                          "into OUT.")
    bake.add_argument("--data", required=True, help="normalised garment folder")
    bake.add_argument("--splits", required=True, help="split table (training frames)")
    bake.add_argument("--out", required=True, help="output folder")
    bake.add_argument("--resolution", type=int, required=True, help="map size R")
    bake.add_argument("--dilation", type=float, default=2.0,
                      help="pixels filled beyond the charts (default 2)")
    bake.add_argument("--refine", choices=["none", "exact", "lsq", "auto"], default="auto",
                      help="exact: correct the bake so wedges read back their vertex "
                      "exactly; lsq: the same with a ridge (coarse R); auto: exact when "
                      "pixels are fine enough, lsq for small meshes, else none (default)")
    bake.add_argument("--fit-box", action="store_true",
                      help="stretch the UVs' bounding box to fill the map (more pixels "
                      "per wedge when the template's UVs leave the square half empty)")
    bake.add_argument("--previews", type=int, default=8, help="maps shown in maps.png")
    bake.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    bake.add_argument("--garment", help="garment name for tracking")
    bake.set_defaults(func=run_bake)


def run_bake(args: argparse.Namespace) -> None:
    import torch

    from clothreg.uv.stage import bake_garment

    if args.threads:
        torch.set_num_threads(args.threads)
    stats = bake_garment(args.data, args.splits, args.out, args.resolution,
                         dilation=args.dilation, refine=args.refine, previews=args.previews,
                         fit_box=args.fit_box)
    params = {k: v for k, v in vars(args).items() if k != "func"}
    with tracking.start_run("bake_uv", args.garment, params=params) as mlflow:
        mlflow.log_metrics({k: float(v) for k, v in stats.items()
                            if isinstance(v, (int, float)) and not isinstance(v, bool)})
        mlflow.log_param("refine_applied", stats["refine_applied"])
    print(stats)
