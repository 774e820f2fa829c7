"""``clothreg train-prior``, ``clothreg sample`` and ``clothreg prior-quality``."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    train = sub.add_parser("train-prior", help="train the diffusion shape prior of a garment",
                           description="Train a DDPM (T=1000, linear beta) on the normalised UV "
                           "displacement maps of one garment. Resumes from OUT/checkpoints/ when "
                           "interrupted. Writes the EMA weights, config.json, the layout, the "
                           "loss curve and a grid of samples into OUT.")
    train.add_argument("--layout", required=True, help="UV layout (.safetensors/.npz) of bake_uv")
    train.add_argument("--maps", required=True, help="maps.npy [N, 3, R, R] of bake_uv")
    train.add_argument("--out", required=True, help="prior folder to write")
    _add_settings_args(train)
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--garment", help="garment name for tracking")
    train.add_argument("--device", help="cpu, cuda, cuda:1 or auto (default: settings.device)")
    train.add_argument("--threads", type=int, help="torch CPU threads (default: settings.threads)")
    train.set_defaults(func=run_train)

    sample = sub.add_parser("sample", help="draw meshes from a trained prior",
                            description="Unconditional DDIM sampling with seam stitching after "
                            "every step; writes sample_<i>.ply (normalised frame, mm) and "
                            "grid.png.")
    sample.add_argument("--prior", required=True, help="prior folder written by train-prior")
    sample.add_argument("-n", type=int, default=8, help="number of samples (default 8)")
    sample.add_argument("--out", required=True, help="output folder")
    sample.add_argument("--seed", type=int, default=0)
    sample.add_argument("--steps", type=int, help="DDIM steps (default: the prior's, 50)")
    sample.add_argument("--eta", type=float, help="DDIM eta (default: the prior's, 0)")
    sample.add_argument("--no-stitch", action="store_true", help="disable seam stitching")
    sample.add_argument("--device", default="auto")
    sample.add_argument("--threads", type=int)
    sample.set_defaults(func=run_sample)

    quality = sub.add_parser("prior-quality", help="prior-quality report of a trained prior",
                             description="For N samples (with and without seam stitching): "
                             "distance to the nearest training frame, edge-length distortion "
                             "against the template and the seam gap. Writes quality.parquet, "
                             "quality.json and quality.png into OUT.")
    quality.add_argument("--prior", required=True, help="prior folder written by train-prior")
    quality.add_argument("--maps", required=True, help="the training maps.npy")
    quality.add_argument("--template", required=True,
                         help="template OBJ (UV wedges; reference edge lengths)")
    quality.add_argument("--out", required=True, help="output folder")
    quality.add_argument("-n", type=int, default=16, help="number of samples (default 16)")
    quality.add_argument("--seed", type=int, default=0)
    quality.add_argument("--garment")
    quality.add_argument("--device", default="auto")
    quality.add_argument("--threads", type=int)
    quality.set_defaults(func=run_quality)


def _add_settings_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="workflow config YAML; its `prior` block is used")
    parser.add_argument("--settings", help="JSON object of prior settings (overrides --config)")


def settings_from_args(args: argparse.Namespace):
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
    from clothreg.prior.stage import train_prior_stage

    _check_device(args)
    train_prior_stage(args.layout, args.maps, args.out, settings_from_args(args), seed=args.seed,
                      garment=args.garment, device=args.device, threads=args.threads)


def run_sample(args: argparse.Namespace) -> None:
    from clothreg.prior.stage import sample_stage

    _check_device(args)
    paths = sample_stage(args.prior, args.out, n=args.n, seed=args.seed, steps=args.steps,
                         eta=args.eta, stitch=not args.no_stitch, device=args.device,
                         threads=args.threads)
    print(f"wrote {len(paths)} meshes and grid.png to {args.out}")


def run_quality(args: argparse.Namespace) -> None:
    from clothreg.prior.stage import quality_stage

    _check_device(args)
    summary = quality_stage(args.prior, args.maps, args.template, args.out, n=args.n,
                            seed=args.seed, garment=args.garment, device=args.device,
                            threads=args.threads)
    print(json.dumps(summary, indent=2))
