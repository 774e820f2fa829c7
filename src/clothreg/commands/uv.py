"""``clothreg bake-uv``: the UV layout and normalised training maps of a garment;
``clothreg preview-uv``: a picture of a few of those maps."""

from __future__ import annotations

import argparse

from clothreg import tracking
from clothreg.commands.arguments import POSITIVE_INT, add_command, add_settings, add_shared


def register(sub: argparse._SubParsersAction) -> None:
    bake = add_command(sub, "bake-uv", run_bake, "bake a garment's training frames into UV maps",
                       fills_folder="out")
    bake.add_argument("--data", required=True, help="normalised garment folder")
    bake.add_argument("--splits", required=True, help="split table (training frames)")
    bake.add_argument("--out", required=True, help="output folder")
    add_settings(bake, "uv", "resolution R, dilation, refine: none, exact, lsq, smooth or auto, "
                 "fit_box")
    add_shared(bake, "threads", "garment")

    preview = add_command(sub, "preview-uv", run_preview, "a picture of a few baked UV maps",
                          fills_folder="out")
    preview.add_argument("--layout", required=True, help="the garment's layout.safetensors")
    preview.add_argument("--maps", required=True, help="its baked maps.npy")
    preview.add_argument("--out", required=True, help="output folder")
    preview.add_argument("-n", type=POSITIVE_INT, default=8,
                         help="maps shown, evenly spaced over maps.npy (default 8)")
    add_shared(preview, "garment")


def run_bake(args: argparse.Namespace) -> None:
    """Build the UV layout (Φ, Ψ, mask, per-channel scale) of the normalised template (the
    mean shape) and bake every training frame into a normalised displacement map. Writes the
    layout, maps.npy [N, 3, R, R], frames.npy, mask.png and stats.json into OUT
    (`clothreg preview-uv` pictures a few of the maps)."""
    import torch

    from clothreg.config import job_block
    from clothreg.uv.settings import PREVIEW_KEYS, UVSettings
    from clothreg.uv.stage import bake_garment

    settings = UVSettings.from_json(args.settings)
    if args.threads:
        torch.set_num_threads(args.threads)
    stats = bake_garment(args.data, args.splits, args.out, settings)
    params = {"data": args.data, "splits": args.splits, "out": args.out,
              **job_block(settings.to_dict(), leave_out=PREVIEW_KEYS),
              "threads": torch.get_num_threads()}
    with tracking.start_run("bake_uv", args.garment, params=params) as mlflow:
        mlflow.log_metrics({k: float(v) for k, v in stats.items()
                            if isinstance(v, (int, float)) and not isinstance(v, bool)})
        mlflow.log_param("refine_applied", stats["refine_applied"])
    print(stats)


def run_preview(args: argparse.Namespace) -> None:
    """Write maps.png into OUT: N of the baked training maps, evenly spaced, their x, y, z
    displacement from the mean shape as red, green, blue."""
    from clothreg.uv.stage import preview_maps

    png = preview_maps(args.layout, args.maps, args.out, args.n)
    with tracking.start_run("preview_uv", args.garment, params={"previews": args.n}) as mlflow:
        mlflow.log_artifact(str(png))
    print(f"wrote {png}")
