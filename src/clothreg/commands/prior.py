"""``clothreg train-prior``, ``clothreg sample`` and ``clothreg prior-quality``."""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING

from clothreg.commands.arguments import (
    POSITIVE_INT,
    add_command,
    add_settings,
    add_shared,
    number,
)

if TYPE_CHECKING:
    from clothreg.prior.settings import PriorSettings


def register(sub: argparse._SubParsersAction) -> None:
    train = add_command(sub, "train-prior", run_train,
                        "train the diffusion shape prior of a garment", fills_folder="out")
    train.add_argument("--layout", required=True, help="UV layout (.safetensors/.npz) of bake_uv")
    train.add_argument("--maps", required=True, help="maps.npy [N, 3, R, R] of bake_uv")
    train.add_argument("--out", required=True, help="prior folder to write")
    train.add_argument("--config", help="workflow config YAML; its `prior` block is used")
    add_settings(train, "prior", "over --config's")
    add_shared(train, "seed", "garment", "device", "threads")

    sample = add_command(sub, "sample", run_sample, "draw meshes from a trained prior")
    add_shared(sample, "prior")
    sample.add_argument("-n", type=POSITIVE_INT, default=8, help="number of samples (default 8)")
    sample.add_argument("--out", required=True, help="output folder")
    sample.add_argument("--steps", type=POSITIVE_INT, help="DDIM steps (default: the prior's, 50)")
    sample.add_argument("--eta", type=number(float, minimum=0, maximum=1),
                        help="DDIM eta in [0, 1] (default: the prior's, 0)")
    sample.add_argument("--no-stitch", action="store_true", help="disable seam stitching")
    add_shared(sample, "seed", "device", "threads", "overwrite")

    quality = add_command(sub, "prior-quality", run_quality,
                          "prior-quality report of a trained prior", fills_folder="out")
    add_shared(quality, "prior")
    quality.add_argument("--maps", required=True, help="the training maps.npy")
    quality.add_argument("--template", required=True,
                         help="template OBJ (UV wedges; reference edge lengths)")
    quality.add_argument("--out", required=True, help="output folder")
    quality.add_argument("-n", type=POSITIVE_INT, default=16, help="number of samples (default 16)")
    add_shared(quality, "seed", "garment", "device", "threads")


def settings_from_args(args: argparse.Namespace) -> PriorSettings:
    from clothreg.config import load_config, parse_json_object
    from clothreg.prior.settings import PriorSettings

    values: dict = {}
    if args.config:
        values.update(load_config(args.config).get("prior", {}))
    if args.settings:
        values.update(parse_json_object(args.settings, "--settings"))
    return PriorSettings.from_dict(values)


def _check_device(args: argparse.Namespace) -> None:
    """A device torch cannot name stops the command before any file is read."""
    from clothreg.config import check_device

    if args.device is not None:
        check_device(args.device, "--device")


def run_train(args: argparse.Namespace) -> None:
    """Train a DDPM (T=1000, linear beta) on the normalised UV displacement maps of one
    garment. Resumes from OUT/checkpoints/ when interrupted. Writes the EMA weights,
    config.json, the layout, the loss curve and a grid of samples into OUT."""
    from clothreg.prior.stage import train_prior_stage

    _check_device(args)
    train_prior_stage(args.layout, args.maps, args.out, settings_from_args(args), seed=args.seed,
                      garment=args.garment, device=args.device, threads=args.threads)


def run_sample(args: argparse.Namespace) -> None:
    """Unconditional DDIM sampling with seam stitching after every step; writes
    sample_<i>.ply (normalised frame, mm) and grid.png."""
    from clothreg.prior.stage import sample_stage

    _check_device(args)
    paths = sample_stage(args.prior, args.out, n=args.n, seed=args.seed, steps=args.steps,
                         eta=args.eta, stitch=not args.no_stitch, device=args.device,
                         threads=args.threads, overwrite=args.overwrite)
    print(f"wrote {len(paths)} meshes and grid.png to {args.out}")


def run_quality(args: argparse.Namespace) -> None:
    """For N samples (with and without seam stitching): distance to the nearest training
    frame, edge-length distortion against the template and the seam gap. Writes
    quality.parquet, quality.json and quality.png into OUT."""
    from clothreg.prior.stage import quality_stage

    _check_device(args)
    summary = quality_stage(args.prior, args.maps, args.template, args.out, n=args.n,
                            seed=args.seed, garment=args.garment, device=args.device,
                            threads=args.threads)
    print(json.dumps(summary, indent=2))
