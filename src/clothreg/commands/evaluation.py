"""``clothreg evaluate``, ``aggregate``, ``figures``, ``floors`` and ``floors-table``: the
metrics of every method, the table, the report's figures and the error floors."""

from __future__ import annotations

import argparse
import warnings

from clothreg import tracking
from clothreg.commands.arguments import (
    NONNEGATIVE_INT,
    add_command,
    add_output_file,
    add_settings,
    add_shared,
)
from clothreg.errors import ClothregWarning


def register(sub: argparse._SubParsersAction) -> None:
    ev = add_command(sub, "evaluate", run_evaluate,
                     "E_v, E_pt, E_ps of one method on one garment")
    ev.add_argument("--method", required=True)
    ev.add_argument("--garment", required=True)
    ev.add_argument("--results", nargs="+", required=True, help="result .npz files")
    add_shared(ev, "normalized", "splits")
    ev.add_argument("--scans", required=True,
                    help="the clean test scans (scans/<garment>/test.npz): every row's fit is "
                         "checked against the same points")
    add_output_file(ev, "--out", (".parquet",), "per-frame metrics parquet")

    agg = add_command(sub, "aggregate", run_aggregate,
                      "frames.parquet, summary.parquet and summary.md")
    agg.add_argument("--tables", nargs="+", required=True)
    agg.add_argument("--methods", nargs="*", help="row order of the summary table")
    agg.add_argument("--out-dir", required=True,
                     help="folder of the three tables (it may hold other files: metrics/)")
    agg.add_argument("--overwrite", action="store_true",
                     help="replace the three tables where they exist in --out-dir")

    fig = add_command(sub, "figures", run_figures,
                      "error plot and error-coloured renders for the report")
    fig.add_argument("--frames-table", required=True, help="metrics/frames.parquet")
    add_output_file(fig, "--error-plot", (".png",),
                    "output PNG: E_v vs E_pt/E_ps of every method", required=False)
    renders = fig.add_argument_group("error-coloured renders of one garment")
    add_output_file(renders, "--renders", (".png",), "output PNG", required=False)
    renders.add_argument("--garment")
    renders.add_argument("--normalized")
    renders.add_argument("--scans", help="scans/<garment>/test.npz")
    renders.add_argument("--results", nargs="+", metavar="FILE",
                         help="result files, each at <...>/<method>/<garment>/<name>.npz")
    renders.add_argument("--per-split", type=NONNEGATIVE_INT, default=2, help="frames per split")
    register_floors(sub)
    register_study(sub)


def register_floors(sub: argparse._SubParsersAction) -> None:
    floors = add_command(sub, "floors", run_floors, "error floors of one garment's test frames")
    add_shared(floors, "prior")
    add_shared(floors, "splits", "normalized")
    floors.add_argument("--coarse", required=True, help="coarse/<method>/<garment>/test.npz")
    floors.add_argument("--maps", required=True, help="uv/<garment>/maps.npy (training maps)")
    floors.add_argument("--quality", required=True, help="the prior's quality/quality.parquet")
    add_settings(floors, "registration.variants.<name>", "ours")
    floors.add_argument("--per-split", type=NONNEGATIVE_INT, default=0,
                        help="test frames per split (0: all)")
    floors.add_argument("--garment", required=True)
    add_output_file(floors, "--out", (".parquet",), "output parquet")
    add_shared(floors, "seed", "threads")

    table = add_command(sub, "floors-table", run_floors_table,
                        "the floors of every garment beside the rows")
    table.add_argument("--floors", nargs="+", required=True, help="per-garment floor tables")
    table.add_argument("--summary", required=True, help="metrics/summary.parquet")
    table.add_argument("--method", default="ours")
    add_output_file(table, "--out-md", (".md",), "output markdown")
    add_output_file(table, "--out-png", (".png",), "output PNG")


def register_study(sub: argparse._SubParsersAction) -> None:
    study = add_command(sub, "study", run_study,
                        "one study's table and E_v plot (noise, table3, seams, prediction, "
                        "cross_subject)")
    study.add_argument("--study", required=True,
                       help="noise, table3, seams, prediction or cross_subject")
    study.add_argument("--tables", nargs="+", required=True,
                       help="per-method metrics (metrics/<method>/<garment>.parquet)")
    study.add_argument("--results", nargs="*", default=[],
                       help="registration shards with seam gaps (seams)")
    study.add_argument("--splits", nargs="*", default=[],
                       help="the folds' split tables, splits/<garment>-fold<k>.parquet "
                            "(cross_subject: their held-out subjects)")
    add_settings(study, "registration", "its variants: tau, stitch, prior")
    add_output_file(study, "--out", (".parquet",), "output parquet")
    add_output_file(study, "--out-md", (".md",), "output markdown")
    add_output_file(study, "--plot", (".png",), "output PNG: E_v against the setting")


def run_evaluate(args: argparse.Namespace) -> None:
    from clothreg.atomic import save_parquet
    from clothreg.dataset import load_garment
    from clothreg.evaluation import evaluate
    from clothreg.scans import load_scans
    from clothreg.splits import load_splits

    truth = load_garment(args.normalized)
    scans = load_scans(args.scans)
    table = evaluate(args.method, args.garment, args.results, truth.vertices,
                     truth.template.faces, load_splits(args.splits),
                     {int(frame): scans.get(frame)[0] for frame in scans.frames})
    save_parquet(args.out, table)
    if table["failed"].any():
        warnings.warn(f"{args.out}: {int(table['failed'].sum())} of {len(table)} fits failed "
                      f"the fit rule against {args.scans} (column 'failed')", ClothregWarning,
                      stacklevel=1)


AGGREGATE_FILES = ("summary.md", "frames.parquet", "summary.parquet")


def run_aggregate(args: argparse.Namespace) -> None:
    from pathlib import Path

    from clothreg.atomic import check_output_file, save_parquet, save_text
    from clothreg.evaluation import failed_note, read_tables, summarize, table2_markdown

    out = Path(args.out_dir)
    # a shared folder (the workflow's metrics/ holds every method's tables): its files,
    # not the folder, are this command's
    for name in AGGREGATE_FILES:
        check_output_file(out / name, (Path(name).suffix,), tuple(args.tables), args.overwrite)
    frames = read_tables(args.tables)
    summary = summarize(frames)
    # the tables the later stages ask for last (clothreg.atomic)
    save_text(out / "summary.md", "# Registration errors (mm)\n\n"
              + table2_markdown(summary, args.methods or None) + failed_note(summary))
    save_parquet(out / "frames.parquet", frames)
    save_parquet(out / "summary.parquet", summary)
    with tracking.start_run("aggregate", params={"methods": sorted(set(frames["method"]))}) \
            as mlflow:
        for row in summary.itertuples():
            for metric in ("E_v", "E_pt", "E_ps", "failed"):
                mlflow.log_metric(f"{row.method}.{row.garment}.{row.split}.{metric}",
                                  float(getattr(row, metric)))
        mlflow.log_artifact(str(out / "summary.md"))
        mlflow.log_artifact(str(out / "frames.parquet"))


def run_figures(args: argparse.Namespace) -> None:
    from pathlib import Path

    import numpy as np

    from clothreg.dataset import load_garment
    from clothreg.evaluation import FRAME_COLUMNS, load_result
    from clothreg.figures import error_plot, error_renders, spread_frames
    from clothreg.io.read import read_parquet
    from clothreg.scans import load_scans
    from clothreg.scans.rig import parse_axis, resolve_up_axis
    from clothreg.splits import TEST_SPLITS

    table = read_parquet(args.frames_table, "frames table", required=FRAME_COLUMNS)
    if args.error_plot:
        error_plot(table, args.error_plot)
    if not args.renders:
        return
    truth = load_garment(args.normalized)
    ours = table[table["garment"] == args.garment]
    frames = [f for split in TEST_SPLITS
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


def run_floors(args: argparse.Namespace) -> None:
    """Per test frame: the UV round trip of the ground truth, the prior guided by every
    ground-truth vertex, the coarse targets, and the nearest training frame (beside that of
    unconditional samples): where a registration's error comes from."""
    import torch

    from clothreg.registration.floors import floors_stage
    from clothreg.registration.settings import RegistrationSettings

    if args.threads:
        torch.set_num_threads(args.threads)
    settings = RegistrationSettings.from_json(args.settings)
    table = floors_stage(args.prior, args.splits, args.normalized, args.coarse, args.maps,
                         args.quality, settings, args.seed, args.garment, args.out,
                         args.per_split or None)
    means = table.groupby(["split", "floor"])["E_v"].mean()
    params = {"seed": args.seed, **settings.to_dict(), "threads": torch.get_num_threads()}
    with tracking.start_run("floors", args.garment, params=params) as mlflow:
        mlflow.log_metrics({f"{floor}.{split}.E_v": float(v)
                            for (split, floor), v in means.items()})
    print(means.to_string())


def run_floors_table(args: argparse.Namespace) -> None:
    import pandas as pd

    from clothreg.atomic import save_text
    from clothreg.figures import floors_plot
    from clothreg.io.read import read_parquet
    from clothreg.registration.floors import (
        FLOOR_COLUMNS,
        SUMMARY_COLUMNS,
        floors_markdown,
        floors_summary,
    )

    floors = pd.concat([read_parquet(p, "floors table", required=FLOOR_COLUMNS)
                        for p in args.floors], ignore_index=True)
    summary = read_parquet(args.summary, "summary table", required=SUMMARY_COLUMNS)
    table = floors_summary(floors, summary, args.method)
    save_text(args.out_md, "# Error floors (E_v, mm)\n\n" + floors_markdown(table))
    floors_plot(table, args.method, args.out_png)


def run_study(args: argparse.Namespace) -> None:
    """A study of the paper beside Table 2: E_v, E_pt, E_ps per method and setting (noise
    level, tau, stitching, prior or held-out subject), and the seams' opening for the
    seams study."""
    from pathlib import Path

    from clothreg.atomic import save_parquet, save_text
    from clothreg.errors import ConfigError
    from clothreg.evaluation import read_tables
    from clothreg.experiments import (
        STUDIES,
        held_out_subject,
        plot_layout,
        seam_gap_frames,
        study_markdown,
        summarize_study,
        with_settings,
    )
    from clothreg.figures import setting_plot
    from clothreg.registration.settings import RegistrationBlock
    from clothreg.splits import load_splits

    if args.study not in STUDIES:
        raise ConfigError(f"--study: {args.study!r} is not a study ({', '.join(STUDIES)})")
    block = RegistrationBlock.from_json(args.settings)
    variants = {name: block.variant(name) for name in block.variants}
    held_out = {Path(p).stem: held_out_subject(load_splits(p), p) for p in args.splits}
    frames = with_settings(read_tables(args.tables), args.study, variants, held_out)
    if args.study == "seams":
        frames = frames.merge(seam_gap_frames(args.results), on=["method", "garment", "frame"],
                              how="left", validate="one_to_one")
    summary = summarize_study(frames, args.study)
    save_parquet(args.out, summary)
    title = STUDIES[args.study]
    save_text(args.out_md, f"# {title} (mm)\n\n" + study_markdown(summary, args.study))
    rows, axes = plot_layout(summary, args.study)
    setting_plot(rows, args.plot, title=title, **axes)
