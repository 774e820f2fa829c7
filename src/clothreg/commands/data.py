"""``clothreg ingest`` and ``clothreg normalize``."""

from __future__ import annotations

import argparse

import numpy as np

from clothreg import tracking
from clothreg.commands.arguments import add_command, add_settings, add_shared, vars_of


def register(sub: argparse._SubParsersAction) -> None:
    ingest = add_command(sub, "ingest", run_ingest,
                         "convert per-frame meshes into the dataset format")
    ingest.add_argument("--frames", required=True, help="directory of per-frame .obj/.ply meshes")
    ingest.add_argument("--template", required=True, help="template OBJ with per-corner UVs")
    ingest.add_argument("--table", help="optional CSV/parquet: source (file name), clip, subject")
    ingest.add_argument("--units", default="mm", choices=["mm", "cm", "m"],
                        help="units of the input meshes (default mm)")
    ingest.add_argument("--pattern", help="glob of the frame files in --frames (default: "
                        "every .obj/.ply), e.g. 'frame_*.ply' when other meshes lie there")
    ingest.add_argument("--strict", action="store_true",
                        help="refuse duplicated frames (default: a warning names them)")
    ingest.add_argument("--garment", help="garment name (default: name of --out)")
    ingest.add_argument("--out", required=True, help="output garment folder")
    add_shared(ingest, "overwrite")

    norm = add_command(sub, "normalize", run_normalize, "Procrustes-normalise a garment folder")
    norm.add_argument("--data", required=True, help="garment folder in the dataset format")
    norm.add_argument("--out", required=True, help="output folder")
    norm.add_argument("--capture", help="garment folder of real frames in the same topology: "
                      "aligned to the mean shape and appended as the test frames")
    norm.add_argument("--train-frames", help="garment folder of registered real frames in the "
                      "same topology: normalised with the frames of --data, always training "
                      "frames")
    add_settings(norm, "normalize", "tol_mm: the convergence threshold in mm, max_iter")
    add_shared(norm, "garment", "overwrite")


def run_ingest(args: argparse.Namespace) -> None:
    """Validate a folder of per-frame meshes (OBJ/PLY, in the template's vertex order) and
    write a garment folder in the clothreg dataset format. Nothing is written when any input
    is bad."""
    from clothreg.ingest import ingest

    data = ingest(args.frames, args.template, args.out, table=args.table, units=args.units,
                  garment=args.garment, pattern=args.pattern, strict=args.strict,
                  overwrite=args.overwrite)
    with tracking.start_run("ingest", data.meta["garment"], params=vars_of(args)) as mlflow:
        mlflow.log_metrics({"frames": len(data.vertices), "vertices": data.template.n_vertices,
                            "wedges": data.template.n_wedges})


def run_normalize(args: argparse.Namespace) -> None:
    """Generalised Procrustes analysis (rotation and translation) of every frame to the mean
    shape; writes the normalised garment folder with per-frame transforms back to world
    coordinates. With --train-frames, the registered real frames there join the analysis
    (appended, flagged training_capture); with --capture, the real frames there follow,
    aligned to that mean."""
    from clothreg.procrustes import NormalizeSettings, normalize_garment

    settings = NormalizeSettings.from_json(args.settings)
    result = normalize_garment(args.data, args.out, settings, overwrite=args.overwrite,
                               capture_dir=args.capture, training_dir=args.train_frames)
    residual = np.linalg.norm(result.aligned - result.mean, axis=-1).mean()
    with tracking.start_run("normalize", args.garment, params=vars_of(args)) as mlflow:
        mlflow.log_metrics({"iterations": result.iterations,
                            "mean_residual_mm": float(residual)})
