"""``clothreg export-model``, ``register --model`` (a user's scans) and its helpers
``export-scans``, ``list-scans`` and ``register-table``."""

from __future__ import annotations

import argparse
from typing import Any

from clothreg import tracking
from clothreg.commands.arguments import (
    NONNEGATIVE_INT,
    add_command,
    add_output_file,
    add_settings,
    add_shared,
)


def register(sub: argparse._SubParsersAction) -> None:
    export = add_command(sub, "export-model", run_export, "a garment bundle of a finished run")
    export.add_argument("--run", required=True, help="results/<run> folder of a finished run")
    export.add_argument("--garment", required=True)
    export.add_argument("--out", required=True, help="output bundle folder (G.clothreg)")
    export.add_argument("--config", help="the run's config file (its registration variant, "
                        "synorim inference settings and seed)")
    export.add_argument("--variant", default="ours", help="registration variant of --config")
    add_settings(export, "registration.variants.<name>", "instead of --config")
    export.add_argument("--synorim", metavar="JSON", help="instead of --config: the `synorim` "
                        "config block as JSON (its inference settings go into the bundle)")
    add_shared(export, "seed", "overwrite")

    scans = add_command(sub, "export-scans", run_export_scans,
                        "scans of a scan set as PLY files (world)")
    scans.add_argument("--scans", required=True, help="scans/<garment>/<set>.npz")
    add_shared(scans, "normalized")
    scans.add_argument("--count", type=NONNEGATIVE_INT, default=0,
                       help="evenly spread scans (0: all)")
    scans.add_argument("--normalized-frame", action="store_true", help="write the scans in "
                       "the normalised frame (register them with --no-align)")
    scans.add_argument("--out", required=True, help="output folder")
    add_shared(scans, "overwrite")

    listing = add_command(sub, "list-scans", run_list_scans,
                          "the scans register --model would read")
    listing.add_argument("--scan", required=True, nargs="+", help="files, folders or globs")
    add_output_file(listing, "--out", (), "output text file, one scan a line")

    table = add_command(sub, "register-table", run_register_table,
                        "one frames table of register --model shards")
    table.add_argument("--shards", nargs="+", required=True, help="register --model folders")
    add_output_file(table, "--out", (".parquet",), "output parquet")
    add_output_file(table, "--out-md", (".md",), "the same table in markdown (the report's)",
                    required=False)


def bundle_settings(args: argparse.Namespace) -> tuple[Any, Any, int]:
    """(registration settings, SyNoRiM inference settings, seed) of --config or the JSONs."""
    from clothreg.coarse.settings import SynorimSettings
    from clothreg.config import load_config
    from clothreg.errors import ConfigError
    from clothreg.registration.settings import RegistrationSettings

    if args.config:
        config = load_config(args.config)
        registration = config.get("registration", {})
        variants = registration.get("variants", {})
        if args.variant not in variants:
            raise ConfigError(f"{args.config}: no registration variant {args.variant!r} "
                              f"(has {sorted(variants)})")
        settings = RegistrationSettings.from_dict(
            {**registration.get("defaults", {}), **variants[args.variant]},
            where=f"{args.config}: registration/variants/{args.variant}")
        synorim = SynorimSettings.from_dict(config.get("synorim", {}), f"{args.config}: synorim")
        return settings, synorim.infer, int(config.get("seed", 0))
    if args.settings:
        return (RegistrationSettings.from_json(args.settings),
                SynorimSettings.from_json(args.synorim, "--synorim").infer, args.seed)
    raise ConfigError("give --config (the run's config file) or --settings")


def run_export(args: argparse.Namespace) -> None:
    """Write <garment>.clothreg/: the prior, SyNoRiM, the UV layout, the normalised template
    (mean shape, UV wedges) and the registration settings of the run's variant, as
    safetensors and JSON with a version and a fingerprint of the training data; clothreg
    register --model reads it without the results tree."""
    from clothreg.atomic import check_output_dir
    from clothreg.bundle import export_bundle, run_inputs

    settings, synorim, seed = bundle_settings(args)
    inputs = run_inputs(args.run, args.garment, settings.prior).values()
    check_output_dir(args.out, (*inputs, args.config), overwrite=args.overwrite)
    where = (f"{args.config}: registration/variants/{args.variant}" if args.config
             else "--settings: variant")
    meta = export_bundle(args.run, args.garment, args.out, settings, synorim, seed,
                         overwrite=args.overwrite, settings_where=where)
    with tracking.start_run("export_model", args.garment,
                            params={"fingerprint": meta["fingerprint"], "seed": seed,
                                    **meta["registration"]}) as mlflow:
        mlflow.log_artifacts(args.out, artifact_path="bundle")
    print(f"wrote {args.out} (fingerprint {meta['fingerprint']})")


def run_export_scans(args: argparse.Namespace) -> None:
    """Write frame_<f>.ply point clouds with normals, in world coordinates, of a scan set: a
    user's capture with a ground truth, for register --model."""
    from clothreg.atomic import check_output_dir
    from clothreg.scans.export import export_scans_ply

    check_output_dir(args.out, (args.scans, args.normalized), overwrite=args.overwrite)
    frames = export_scans_ply(args.scans, args.normalized, args.out, args.count,
                              world=not args.normalized_frame, overwrite=args.overwrite)
    print(f"wrote {len(frames)} scans to {args.out}")


def run_list_scans(args: argparse.Namespace) -> None:
    from clothreg.atomic import check_output_file, save_text
    from clothreg.registration.user_scans import scan_files, scan_inputs

    files = scan_files(args.scan)
    # The CLI checked --out against the paths given; a scan found in a folder or glob
    # is an input as well, even with --overwrite.
    check_output_file(args.out, (), scan_inputs(args.scan, files), overwrite=args.overwrite)
    save_text(args.out, "".join(f"{p}\n" for p in files))


def run_register_model(args: argparse.Namespace) -> None:
    """``register --model``: a sequence of scans; failed fits end with exit status 1."""
    import math
    from pathlib import Path

    import torch

    from clothreg.atomic import check_output_dir
    from clothreg.bundle import load_bundle
    from clothreg.config import parse_json_object
    from clothreg.errors import InputError
    from clothreg.registration.residuals import FitThresholds
    from clothreg.registration.user_scans import (
        COARSE_CHOICES,
        ScanOptions,
        register_sequence,
        scan_files,
        scan_inputs,
    )

    if args.targets:
        raise InputError("--targets belongs to the --prior form; with --model give "
                         "--coarse MESH")
    if args.align_iterations < 0:
        raise InputError(f"--align-iterations {args.align_iterations}: must be 0 or more")
    if args.coarse not in COARSE_CHOICES and not Path(args.coarse).is_file():
        raise InputError(f"{args.coarse}: --coarse is synorim, none or a mesh file")
    thresholds = FitThresholds.from_json(args.fit_rule, "--fit-rule")
    every = scan_files(args.scan)
    first, files = shard_of(every, args.shard, args.frames_per_job)
    # every scan of the sequence, not only the shard's: another shard reads the others
    check_output_dir(args.out, (args.model, *scan_inputs(args.scan, every), args.keypoints),
                     overwrite=args.overwrite)
    overrides = parse_json_object(args.settings, "--settings") if args.settings else {}
    if args.threads:
        torch.set_num_threads(args.threads)
    bundle = load_bundle(args.model, overrides)  # the overrides checked before any work
    options = ScanOptions(coarse=args.coarse, keypoints=args.keypoints,
                          align=not args.no_align, align_iterations=args.align_iterations,
                          seed=bundle.seed if args.seed is None else args.seed,
                          overwrite=args.overwrite, progress=not args.no_progress,
                          thresholds=thresholds)
    table = register_sequence(bundle, files, args.out, bundle.settings, options, first_frame=first)
    failed = table[table["failed"]]
    rms = table["p2p_rms_mm"].median()  # NaN when no scan had points to measure
    median = "none" if math.isnan(rms) else f"{rms:.2f} mm"
    print(f"registered {len(table)} scans into {args.out}: median point-to-plane RMS "
          f"{median}, {len(failed)} failed ({Path(args.out) / 'frames.parquet'})")
    if len(failed) and not args.keep_going:
        raise InputError(f"{failed['scan'].iloc[0]}: {len(failed)} of {len(table)} scans "
                         "failed (flagged in frames.parquet, each warned above; --keep-going "
                         "exits 0)")


def shard_of(files: list[Any], shard: int, frames_per_job: int) -> tuple[int, list[Any]]:
    """(place of the first, the scans) of ``--shard`` of the sequence; a shard past its end
    is refused, as it would write an empty output folder and exit 0."""
    from clothreg.errors import InputError

    if not frames_per_job:
        if shard:
            raise InputError(f"--shard {shard}: needs --frames-per-job (scans per shard)")
        return 0, files
    first = shard * frames_per_job
    if first >= len(files):
        shards = -(-len(files) // frames_per_job)
        raise InputError(f"--shard {shard}: past the end (the {len(files)} scans make "
                         f"shards 0-{shards - 1} of {frames_per_job})")
    return first, files[first:first + frames_per_job]


def run_register_table(args: argparse.Namespace) -> None:
    from pathlib import Path

    import pandas as pd

    from clothreg.atomic import save_parquet, save_text
    from clothreg.io.read import read_parquet
    from clothreg.registration.user_scans import TABLE_FILE, scans_markdown

    parts = [read_parquet(Path(d) / TABLE_FILE, "frames table").assign(shard=Path(d).name)
             for d in args.shards]
    table = pd.concat(parts, ignore_index=True)
    if args.out_md:  # first: the parquet table, which later jobs read, is the last write
        save_text(args.out_md, scans_markdown(table))
    save_parquet(args.out, table)
    print(f"{len(table)} scans, {int(table['failed'].sum())} failed fits")
