"""``clothreg register``, ``register-shard``, ``evaluate``, ``aggregate``, ``figures``."""

from __future__ import annotations

import argparse

from clothreg import tracking
from clothreg.commands.data import add_overwrite_arg

MESH_SUFFIXES = (".ply", ".obj")


def _settings(text: str | None):
    from clothreg.config import parse_json_object
    from clothreg.registration.settings import RegistrationSettings

    return RegistrationSettings.from_dict(parse_json_object(text, "--settings") if text else {},
                                          where="--settings")


def register(sub: argparse._SubParsersAction) -> None:
    one = sub.add_parser("register", help="register the template to a user's scans",
                         description="Register a garment to scans (PLY point clouds or "
                         "meshes, millimetres) with the whole method: rigid alignment, "
                         "SyNoRiM coarse targets, then multi-stage manifold guidance of the "
                         "prior. With --model BUNDLE (clothreg export-model), --scan may be "
                         "a file, folders or globs (a sequence, registered in order and "
                         "resumable) and --out is a folder of <scan>.obj (with the "
                         "template's UVs) and <scan>.ply meshes and frames.parquet (fit "
                         "residuals, seconds, failed). The older --prior form registers one "
                         "scan to one mesh file, with the aligned mean shape as targets.")
    source = one.add_mutually_exclusive_group(required=True)
    source.add_argument("--model", help="garment bundle folder (clothreg export-model)")
    source.add_argument("--prior", help="trained prior folder (train-prior; one scan only)")
    one.add_argument("--scan", required=True, nargs="+", help="scan file(s), folder(s) of "
                     "scans or quoted globs: .ply/.pcd/.xyz points, mm; normals are "
                     "estimated when missing")
    one.add_argument("--out", required=True, help="with --model: output folder; with "
                     "--prior: output mesh (.ply or .obj)")
    one.add_argument("--coarse", default="synorim", metavar="synorim|none|MESH",
                     help="early-stage targets (--model): the bundle's SyNoRiM (default), "
                     "none (point-to-plane guidance at every step), or a mesh in the "
                     "template's topology, in the scans' coordinates")
    one.add_argument("--keypoints", help="CSV of sparse keypoints (vertex, x, y, z[, scan]) "
                     "in the scans' coordinates: the early-stage targets instead of coarse "
                     "ones (with --coarse none)")
    one.add_argument("--targets", help="--prior form: coarse targets, a mesh in the template's "
                     "topology or a [V,3] .npy (default: the rigidly aligned mean shape)")
    one.add_argument("--keep-going", action="store_true",
                     help="exit 0 even when fits failed (they stay flagged in the table)")
    one.add_argument("--no-align", action="store_true",
                     help="the scans are already in the prior's normalised frame")
    one.add_argument("--align-iterations", type=int, default=10, metavar="N",
                     help="--model with SyNoRiM: after the ICP of the mean shape, place the "
                     "scan where SyNoRiM's result is Procrustes-aligned to the mean, up to N "
                     "times until it settles (default 10; 0: ICP only)")
    one.add_argument("--settings", help="JSON of registration settings over the bundle's "
                     "(tau, rho, device, ...)")
    one.add_argument("--seed", type=int, help="seed (default: the bundle's, else 0)")
    one.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    one.add_argument("--no-progress", action="store_true")
    one.add_argument("--shard", type=int, default=0, help="with --frames-per-job: register "
                     "only scans [shard * n, (shard + 1) * n) of the sequence")
    one.add_argument("--frames-per-job", type=int, default=0, help="scans per shard")
    one.add_argument("--overwrite", action="store_true", help="register every scan again "
                     "and replace existing outputs, also in a folder clothreg did not make")
    one.set_defaults(func=run_register)

    shard = sub.add_parser("register-shard", help="register one shard of a garment's test frames")
    shard.add_argument("--prior", required=True)
    shard.add_argument("--scans", required=True, help="scans/<garment>/test.npz")
    shard.add_argument("--splits", required=True, help="splits/<garment>.parquet")
    shard.add_argument("--normalized", required=True, help="normalized/<garment>/ folder")
    shard.add_argument("--coarse", help="coarse/<method>/<garment>/test.npz (early targets)")
    shard.add_argument("--shard", type=int, required=True)
    shard.add_argument("--frames-per-job", type=int, required=True)
    shard.add_argument("--settings", help="JSON of the variant's settings")
    shard.add_argument("--seed", type=int, default=0)
    shard.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    shard.add_argument("--method", default="ours")
    shard.add_argument("--garment")
    shard.add_argument("--out", required=True, help="shard .npz (frames, vertices, seconds)")
    shard.add_argument("--meshes", required=True, help="folder for the PLY meshes")
    add_overwrite_arg(shard)
    shard.set_defaults(func=run_register_shard)

    ev = sub.add_parser("evaluate", help="E_v, E_pt, E_ps of one method on one garment")
    ev.add_argument("--method", required=True)
    ev.add_argument("--garment", required=True)
    ev.add_argument("--results", nargs="+", required=True, help="result .npz files")
    ev.add_argument("--normalized", required=True, help="normalized/<garment>/ (ground truth)")
    ev.add_argument("--splits", required=True)
    ev.add_argument("--out", required=True, help="per-frame metrics parquet")
    ev.set_defaults(func=run_evaluate)

    agg = sub.add_parser("aggregate", help="frames.parquet, summary.parquet and summary.md")
    agg.add_argument("--tables", nargs="+", required=True)
    agg.add_argument("--methods", nargs="*", help="row order of the summary table")
    agg.add_argument("--out-dir", required=True)
    agg.set_defaults(func=run_aggregate)
    register_figures(sub)
    register_floors(sub)
    register_tune(sub)


def run_register(args: argparse.Namespace) -> None:
    if args.model is None:
        run_register_prior(args)
        return
    from clothreg.commands.bundle import run_register_model

    run_register_model(args)


def run_register_prior(args: argparse.Namespace) -> None:
    from clothreg.atomic import check_output_file
    from clothreg.errors import ConfigError
    from clothreg.registration.stage import register_scan_stage

    if len(args.scan) != 1 or args.keypoints or args.coarse != "synorim":
        raise ConfigError("--prior registers one --scan, with --targets; sequences, "
                          "--coarse and --keypoints need --model BUNDLE")
    settings = _settings(args.settings)
    check_output_file(args.out, MESH_SUFFIXES, inputs=(args.prior, args.scan[0], args.targets),
                      overwrite=args.overwrite)
    register_scan_stage(args.prior, args.scan[0], args.out, settings,
                        targets_path=args.targets, align=not args.no_align,
                        seed=args.seed or 0)
    print(f"wrote {args.out}")


def run_register_shard(args: argparse.Namespace) -> None:
    import torch

    from clothreg.atomic import check_output_dir, check_output_file
    from clothreg.registration.stage import register_shard_stage

    settings = _settings(args.settings)
    inputs = (args.prior, args.scans, args.splits, args.normalized, args.coarse)
    check_output_file(args.out, (".npz",), inputs, overwrite=args.overwrite)
    check_output_dir(args.meshes, inputs, overwrite=args.overwrite)
    if args.threads:
        torch.set_num_threads(args.threads)
    info = register_shard_stage(args.prior, args.scans, args.splits, args.normalized,
                                args.shard, args.frames_per_job, settings, args.seed,
                                args.out, args.meshes, coarse_path=args.coarse,
                                overwrite=args.overwrite)
    with tracking.start_run(f"register/{args.method}", args.garment,
                            params={"shard": args.shard, **info}) as mlflow:
        mlflow.log_metric("seconds_per_frame", info["seconds_per_frame"])


def run_evaluate(args: argparse.Namespace) -> None:
    import pandas as pd

    from clothreg.atomic import save_parquet
    from clothreg.dataset import load_garment
    from clothreg.evaluation import evaluate

    truth = load_garment(args.normalized)
    table = evaluate(args.method, args.garment, args.results, truth.vertices,
                     truth.template.faces, pd.read_parquet(args.splits))
    save_parquet(args.out, table)


def run_aggregate(args: argparse.Namespace) -> None:
    from pathlib import Path

    from clothreg.atomic import save_parquet, save_text
    from clothreg.evaluation import read_tables, summarize, table2_markdown

    frames = read_tables(args.tables)
    summary = summarize(frames)
    out = Path(args.out_dir)
    save_parquet(out / "frames.parquet", frames)
    save_parquet(out / "summary.parquet", summary)
    save_text(out / "summary.md", "# Registration errors (mm)\n\n"
              + table2_markdown(summary, args.methods or None))
    with tracking.start_run("aggregate", params={"methods": sorted(set(frames["method"]))}) \
            as mlflow:
        for row in summary.itertuples():
            for metric in ("E_v", "E_pt", "E_ps"):
                mlflow.log_metric(f"{row.method}.{row.garment}.{row.split}.{metric}",
                                  float(getattr(row, metric)))
        mlflow.log_artifact(str(out / "summary.md"))
        mlflow.log_artifact(str(out / "frames.parquet"))


def register_figures(sub: argparse._SubParsersAction) -> None:
    fig = sub.add_parser("figures", help="error plot and error-coloured renders for the report")
    fig.add_argument("--frames-table", required=True, help="metrics/frames.parquet")
    fig.add_argument("--error-plot", help="output PNG: E_v vs E_pt/E_ps of every method")
    renders = fig.add_argument_group("error-coloured renders of one garment")
    renders.add_argument("--renders", help="output PNG")
    renders.add_argument("--garment")
    renders.add_argument("--normalized")
    renders.add_argument("--scans", help="scans/<garment>/test.npz")
    renders.add_argument("--results", nargs="+", metavar="FILE",
                         help="result files, each at <...>/<method>/<garment>/<name>.npz")
    renders.add_argument("--per-split", type=int, default=2, help="frames per split")
    fig.set_defaults(func=run_figures)


def run_figures(args: argparse.Namespace) -> None:
    from pathlib import Path

    import numpy as np
    import pandas as pd

    from clothreg.dataset import load_garment
    from clothreg.evaluation import load_result
    from clothreg.figures import error_plot, error_renders, spread_frames
    from clothreg.scans import load_scans
    from clothreg.scans.rig import parse_axis, resolve_up_axis

    table = pd.read_parquet(args.frames_table)
    if args.error_plot:
        error_plot(table, args.error_plot)
    if not args.renders:
        return
    truth = load_garment(args.normalized)
    ours = table[table["garment"] == args.garment]
    frames = [f for split in ("interpolation", "extrapolation")
              for f in spread_frames(ours.loc[ours["split"] == split, "frame"], args.per_split)]
    results: dict[str, dict[int, np.ndarray]] = {}
    for path in args.results:
        method = Path(path).parent.parent.name
        for frame, verts, _ in zip(*load_result(path), strict=True):
            if int(frame) in frames:
                results.setdefault(method, {})[int(frame)] = verts
    scans = load_scans(args.scans)
    up = int(np.abs(parse_axis(resolve_up_axis("auto", truth.meta)[0])).argmax())
    error_renders(frames, np.asarray(truth.vertices, dtype=np.float64), truth.template.faces,
                  {f: scans.get(f)[0] for f in frames}, results, args.renders, up_axis=up)


def register_floors(sub: argparse._SubParsersAction) -> None:
    floors = sub.add_parser("floors", help="error floors of one garment's test frames",
                            description="Per test frame: the UV round trip of the ground "
                            "truth, the prior guided by every ground-truth vertex, the coarse "
                            "targets, and the nearest training frame (beside that of "
                            "unconditional samples): where a registration's error comes from.")
    floors.add_argument("--prior", required=True)
    floors.add_argument("--splits", required=True)
    floors.add_argument("--normalized", required=True, help="normalized/<garment>/ folder")
    floors.add_argument("--coarse", required=True, help="coarse/<method>/<garment>/test.npz")
    floors.add_argument("--maps", required=True, help="uv/<garment>/maps.npy (training maps)")
    floors.add_argument("--quality", required=True, help="the prior's quality/quality.parquet")
    floors.add_argument("--settings", help="JSON of the registration settings (ours)")
    floors.add_argument("--per-split", type=int, default=0, help="test frames per split (0: all)")
    floors.add_argument("--seed", type=int, default=0)
    floors.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    floors.add_argument("--garment", required=True)
    floors.add_argument("--out", required=True, help="output parquet")
    floors.set_defaults(func=run_floors)

    table = sub.add_parser("floors-table", help="the floors of every garment beside the rows")
    table.add_argument("--floors", nargs="+", required=True, help="per-garment floor tables")
    table.add_argument("--summary", required=True, help="metrics/summary.parquet")
    table.add_argument("--method", default="ours")
    table.add_argument("--out-md", required=True)
    table.add_argument("--out-png", required=True)
    table.set_defaults(func=run_floors_table)


def run_floors(args: argparse.Namespace) -> None:
    import torch

    from clothreg.registration.floors import floors_stage

    if args.threads:
        torch.set_num_threads(args.threads)
    table = floors_stage(args.prior, args.splits, args.normalized, args.coarse, args.maps,
                         args.quality, _settings(args.settings), args.seed, args.garment,
                         args.out, args.per_split or None)
    means = table.groupby(["split", "floor"])["E_v"].mean()
    with tracking.start_run("floors", args.garment) as mlflow:
        mlflow.log_metrics({f"{floor}.{split}.E_v": float(v)
                            for (split, floor), v in means.items()})
    print(means.to_string())


def run_floors_table(args: argparse.Namespace) -> None:
    import pandas as pd

    from clothreg.atomic import save_text
    from clothreg.figures import floors_plot
    from clothreg.registration.floors import floors_markdown, floors_summary

    floors = pd.concat([pd.read_parquet(p) for p in args.floors], ignore_index=True)
    table = floors_summary(floors, pd.read_parquet(args.summary), args.method)
    save_text(args.out_md, "# Error floors (E_v, mm)\n\n" + floors_markdown(table))
    floors_plot(table, args.method, args.out_png)


def register_tune(sub: argparse._SubParsersAction) -> None:
    tune = sub.add_parser("tune-registration", help="sweep registration settings on validation",
                          description="Register the validation frames with the base settings "
                          "and with each swept value of one setting at a time; writes the "
                          "per-frame errors (the curves settings are chosen from). Test "
                          "frames are never read.")
    tune.add_argument("--prior", required=True)
    tune.add_argument("--scans", required=True, help="scans/<garment>/validation.npz")
    tune.add_argument("--coarse", required=True, help="coarse/<method>/<garment>/validation.npz")
    tune.add_argument("--splits", required=True)
    tune.add_argument("--normalized", required=True)
    tune.add_argument("--settings", help="JSON of the base settings (the ours variant)")
    tune.add_argument("--sweep", required=True,
                      help='JSON {setting: [values]}, e.g. \'{"rho": [0.1, 0.3, 1.0]}\'')
    tune.add_argument("--per-split", type=int, default=0, help="frames per split (0: all)")
    tune.add_argument("--seed", type=int, default=0)
    tune.add_argument("--threads", type=int, default=0)
    tune.add_argument("--garment")
    tune.add_argument("--out", required=True, help="output parquet")
    tune.set_defaults(func=run_tune)

    summary = sub.add_parser("tune-summary", help="tables and curves of the validation sweeps")
    summary.add_argument("--registration", nargs="+", required=True,
                         help="tune-registration tables, one per garment")
    summary.add_argument("--coarse", nargs="*", default=[],
                         help="eval-coarse CSVs of SyNoRiM iteration counts, one per garment")
    summary.add_argument("--garments", nargs="+", required=True, help="in the order of the files")
    summary.add_argument("--out-md", required=True)
    summary.add_argument("--out-png", required=True)
    summary.set_defaults(func=run_tune_summary)


def run_tune(args: argparse.Namespace) -> None:
    import re

    import torch

    from clothreg.config import parse_json_object
    from clothreg.errors import ConfigError
    from clothreg.registration.tune import sweep_summary, tune_stage

    if args.threads:
        torch.set_num_threads(args.threads)
    sweep = parse_json_object(args.sweep, "--sweep")
    if not all(isinstance(v, list) for v in sweep.values()):
        raise ConfigError("--sweep must be a JSON object of setting -> list of values")
    table = tune_stage(args.prior, args.scans, args.coarse, args.splits, args.normalized,
                       _settings(args.settings), sweep, args.seed, args.out,
                       args.per_split or None)
    summary = sweep_summary(table)
    with tracking.start_run("tune_registration", args.garment) as mlflow:
        # MLflow names allow alphanumerics, _ - . space : / only.
        mlflow.log_metrics({re.sub(r"[^\w.\- :/]", "_", f"{r.setting}:{r.value}.{r.split}.E_v"):
                            float(r.E_v) for r in summary.itertuples()})
    print(summary.to_string(index=False))


def run_tune_summary(args: argparse.Namespace) -> None:
    import pandas as pd

    from clothreg.atomic import save_text
    from clothreg.errors import InputError
    from clothreg.figures import sweep_curves
    from clothreg.registration.tune import coarse_sweep, sweep_summary, sweeps_markdown

    if len(args.registration) != len(args.garments) or \
            (args.coarse and len(args.coarse) != len(args.garments)):
        raise InputError("tune-summary: give one --registration (and --coarse) file per garment")
    parts = []
    for i, garment in enumerate(args.garments):
        parts.append(sweep_summary(pd.read_parquet(args.registration[i])).assign(garment=garment))
        if args.coarse:
            parts.append(coarse_sweep(pd.read_csv(args.coarse[i])).assign(garment=garment))
    summary = pd.concat(parts, ignore_index=True)
    save_text(args.out_md, sweeps_markdown(summary))
    sweep_curves(summary, args.out_png)
