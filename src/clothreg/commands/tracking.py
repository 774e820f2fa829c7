"""``clothreg flush-tracking``: write the MLflow runs a workflow's jobs spooled."""

from __future__ import annotations

import argparse
from pathlib import Path

from clothreg.commands.arguments import add_command


def register(sub: argparse._SubParsersAction) -> None:
    parser = add_command(sub, "flush-tracking", run_flush,
                         "write the MLflow runs that a workflow's jobs spooled")
    parser.add_argument("--spool", required=True,
                        help="spool folder (results/<run>/mlflow_spool with mlflow.live: false)")


def run_flush(args: argparse.Namespace) -> None:
    """Write every finished run spooled in --spool into its MLflow store (the workflow does
    it when it ends; this is for a flush that a broken or busy store refused)."""
    from clothreg.tracking_spool import flush_spool

    written = flush_spool(Path(args.spool))
    print(f"{args.spool}: {written} MLflow run(s) written")
