"""``clothreg tune-registration`` and ``clothreg tune-summary``: settings swept on the
validation frames only, and the curves the config's settings are read from."""

from __future__ import annotations

import argparse

from clothreg import tracking
from clothreg.commands.arguments import (
    NONNEGATIVE_INT,
    add_command,
    add_output_file,
    add_settings,
    add_shared,
)


def register(sub: argparse._SubParsersAction) -> None:
    tune = add_command(sub, "tune-registration", run_tune,
                       "sweep registration settings on validation")
    add_shared(tune, "prior")
    tune.add_argument("--scans", required=True, help="scans/<garment>/validation.npz")
    tune.add_argument("--coarse", required=True, help="coarse/<method>/<garment>/validation.npz")
    add_shared(tune, "splits", "normalized")
    add_settings(tune, "registration.variants.<name>", "the base settings: the ours variant")
    tune.add_argument("--sweep", required=True,
                      help='JSON {setting: [values]}, e.g. \'{"rho": [0.1, 0.3, 1.0]}\'')
    tune.add_argument("--per-split", type=NONNEGATIVE_INT, default=0,
                      help="frames per split (0: all)")
    add_output_file(tune, "--out", (".parquet",), "output parquet")
    add_shared(tune, "seed", "threads", "garment")

    summary = add_command(sub, "tune-summary", run_tune_summary,
                          "tables and curves of the validation sweeps")
    summary.add_argument("--registration", nargs="+", required=True,
                         help="tune-registration tables, one per garment")
    summary.add_argument("--coarse", nargs="*", default=[],
                         help="eval-coarse CSVs of SyNoRiM iteration counts, one per garment")
    summary.add_argument("--garments", nargs="+", required=True, help="in the order of the files")
    add_output_file(summary, "--out-md", (".md",), "output markdown")
    add_output_file(summary, "--out-png", (".png",), "output PNG")


def run_tune(args: argparse.Namespace) -> None:
    """Register the validation frames with the base settings and with each swept value of
    one setting at a time; writes the per-frame errors (the curves settings are chosen
    from). Test frames are never read."""
    import re

    import torch

    from clothreg.config import parse_json_object
    from clothreg.errors import ConfigError
    from clothreg.registration.settings import RegistrationSettings
    from clothreg.registration.tune import sweep_summary, tune_stage

    if args.threads:
        torch.set_num_threads(args.threads)
    sweep = parse_json_object(args.sweep, "--sweep")
    if not all(isinstance(v, list) for v in sweep.values()):
        raise ConfigError("--sweep must be a JSON object of setting -> list of values")
    base = RegistrationSettings.from_json(args.settings)
    table = tune_stage(args.prior, args.scans, args.coarse, args.splits, args.normalized, base,
                       sweep, args.seed, args.out, args.per_split or None)
    summary = sweep_summary(table)
    params = {"seed": args.seed, **base.to_dict(), "sweep": sweep,
              "threads": torch.get_num_threads()}
    with tracking.start_run("tune_registration", args.garment, params=params) as mlflow:
        # MLflow names allow alphanumerics, _ - . space : / only.
        mlflow.log_metrics({re.sub(r"[^\w.\- :/]", "_", f"{r.setting}:{r.value}.{r.split}.E_v"):
                            float(r.E_v) for r in summary.itertuples()})
    print(summary.to_string(index=False))


def run_tune_summary(args: argparse.Namespace) -> None:
    import pandas as pd

    from clothreg.atomic import save_text
    from clothreg.errors import InputError
    from clothreg.figures import sweep_curves
    from clothreg.io.read import read_csv, read_parquet
    from clothreg.registration.tune import (
        COARSE_COLUMNS,
        SWEEP_COLUMNS,
        coarse_sweep,
        sweep_summary,
        sweeps_markdown,
    )

    if len(args.registration) != len(args.garments) or \
            (args.coarse and len(args.coarse) != len(args.garments)):
        raise InputError("tune-summary: give one --registration (and --coarse) file per garment")
    parts = []
    for i, garment in enumerate(args.garments):
        sweep = read_parquet(args.registration[i], "sweep table", required=SWEEP_COLUMNS)
        parts.append(sweep_summary(sweep).assign(garment=garment))
        if args.coarse:
            coarse = read_csv(args.coarse[i], "coarse sweep table", required=COARSE_COLUMNS)
            parts.append(coarse_sweep(coarse).assign(garment=garment))
    summary = pd.concat(parts, ignore_index=True)
    save_text(args.out_md, sweeps_markdown(summary))
    sweep_curves(summary, args.out_png)
