"""``clothreg register`` (a user's scans) and ``clothreg register-shard`` (the workflow's
test frames)."""

from __future__ import annotations

import argparse
import warnings

from clothreg import tracking
from clothreg.commands.arguments import (
    NONNEGATIVE_INT,
    POSITIVE_INT,
    add_command,
    add_output_file,
    add_settings,
    add_shared,
)

MESH_SUFFIXES = (".ply", ".obj")


def register(sub: argparse._SubParsersAction) -> None:
    one = add_command(sub, "register", run_register, "register the template to a user's scans")
    source = one.add_mutually_exclusive_group(required=True)
    source.add_argument("--model", help="garment bundle folder (clothreg export-model)")
    source.add_argument("--prior", help="trained prior folder (train-prior; one scan only)")
    one.add_argument("--scan", required=True, nargs="+", help="scan file(s), folder(s) of "
                     "scans or quoted globs: .ply/.pcd/.xyz points, or .obj/.stl/.off/.glb/.ply "
                     "meshes (their surface sampled; a folder lists .ply/.pcd/.xyz only, name "
                     "or glob the others), mm; normals are estimated when missing")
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
    one.add_argument("--fit-rule", metavar="JSON",
                     help="the failed-fit rule as JSON, keys left out keep their "
                     "defaults: min_within (0.7 of the scan points within 5 mm), max_rms_mm "
                     "(8), extent_ratio ([0.75, 1.33]); a noisy scanner lowers min_within "
                     "(docs/registration.md, \"Noisy scans\")")
    one.add_argument("--no-align", action="store_true",
                     help="the scans are already in the prior's normalised frame")
    one.add_argument("--align-iterations", type=NONNEGATIVE_INT, default=10, metavar="N",
                     help="--model with SyNoRiM: after the ICP of the mean shape, place the "
                     "scan where SyNoRiM's result is Procrustes-aligned to the mean, up to N "
                     "times until it settles (default 10; 0: ICP only)")
    add_settings(one, "registration.variants.<name>", "over the bundle's: tau, rho, device, ...")
    one.add_argument("--seed", type=NONNEGATIVE_INT, help="seed (default: the bundle's, else 0)")
    add_shared(one, "threads", "no-progress")
    one.add_argument("--shard", type=NONNEGATIVE_INT, default=0,
                     help="with --frames-per-job n: register only scans "
                     "[shard * n, (shard + 1) * n) of the sequence")
    one.add_argument("--frames-per-job", type=NONNEGATIVE_INT, default=0,
                     help="scans per shard (0: the whole sequence, one job)")
    one.add_argument("--overwrite", action="store_true", help="register every scan again "
                     "and replace existing outputs, also in a folder clothreg did not make")

    shard = add_command(sub, "register-shard", run_register_shard,
                        "register one shard of a garment's test frames")
    add_shared(shard, "prior")
    shard.add_argument("--scans", required=True, help="scans/<garment>/test.npz")
    add_shared(shard, "splits", "normalized")
    shard.add_argument("--coarse", help="coarse/<method>/<garment>/test.npz (early targets)")
    shard.add_argument("--shard", type=NONNEGATIVE_INT, required=True)
    shard.add_argument("--frames-per-job", type=POSITIVE_INT, required=True)
    add_settings(shard, "registration.variants.<name>")
    shard.add_argument("--method", default="ours")
    add_output_file(shard, "--out", (".npz",), "shard .npz (frames, vertices, seconds)")
    shard.add_argument("--meshes", required=True, help="folder for the PLY meshes")
    add_shared(shard, "seed", "threads", "garment", "overwrite")


def run_register(args: argparse.Namespace) -> None:
    """Register a garment to scans (PLY point clouds or meshes, millimetres) with the whole
    method: rigid alignment, SyNoRiM coarse targets, then multi-stage manifold guidance of
    the prior. With --model BUNDLE (clothreg export-model), --scan may be a file, folders or
    globs (a sequence, registered in order and resumable) and --out is a folder of
    <scan>.obj (with the template's UVs) and <scan>.ply meshes and frames.parquet (fit
    residuals, seconds, failed). The older --prior form registers one scan to one mesh file,
    with the aligned mean shape as targets."""
    if args.model is None:
        run_register_prior(args)
        return
    from clothreg.commands.bundle import run_register_model

    run_register_model(args)


def run_register_prior(args: argparse.Namespace) -> None:
    """``register --prior``: one scan; a failed fit ends with exit status 1, as with --model."""
    from clothreg.atomic import check_output_file
    from clothreg.errors import ClothregWarning, ConfigError, InputError
    from clothreg.registration.residuals import FitThresholds
    from clothreg.registration.settings import RegistrationSettings
    from clothreg.registration.stage import register_scan_stage

    if len(args.scan) != 1 or args.keypoints or args.coarse != "synorim":
        raise ConfigError("--prior registers one --scan, with --targets; sequences, "
                          "--coarse and --keypoints need --model BUNDLE")
    settings = RegistrationSettings.from_json(args.settings)
    thresholds = FitThresholds.from_json(args.fit_rule, "--fit-rule")
    check_output_file(args.out, MESH_SUFFIXES, inputs=(args.prior, args.scan[0], args.targets),
                      overwrite=args.overwrite)
    check = register_scan_stage(args.prior, args.scan[0], args.out, settings,
                                targets_path=args.targets, align=not args.no_align,
                                seed=args.seed or 0, thresholds=thresholds)
    print(f"wrote {args.out}: point-to-plane RMS {check['p2p_rms_mm']:.2f} mm, "
          f"{check['within_5mm']:.0%} of the scan points within 5 mm")
    if not check["failed"]:
        return
    if not args.keep_going:
        raise InputError(f"{args.scan[0]}: failed fit: {check['problem']} (the mesh is "
                         f"written to {args.out}; --keep-going exits 0)")
    warnings.warn(f"{args.scan[0]}: failed fit: {check['problem']}", ClothregWarning,
                  stacklevel=1)


def run_register_shard(args: argparse.Namespace) -> None:
    import torch

    from clothreg.atomic import check_output_dir
    from clothreg.registration.settings import RegistrationSettings
    from clothreg.registration.stage import register_shard_stage

    settings = RegistrationSettings.from_json(args.settings)
    inputs = (args.prior, args.scans, args.splits, args.normalized, args.coarse)
    check_output_dir(args.meshes, inputs, overwrite=args.overwrite)
    if args.threads:
        torch.set_num_threads(args.threads)
    info = register_shard_stage(args.prior, args.scans, args.splits, args.normalized,
                                args.shard, args.frames_per_job, settings, args.seed,
                                args.out, args.meshes, coarse_path=args.coarse,
                                overwrite=args.overwrite)
    params = {"shard": args.shard, "seed": args.seed, **info, **settings.to_dict(),
              "threads": torch.get_num_threads()}
    with tracking.start_run(f"register/{args.method}", args.garment, params=params) as mlflow:
        mlflow.log_metric("seconds_per_frame", info["seconds_per_frame"])
