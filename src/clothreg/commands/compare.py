"""``clothreg compare``: two MLflow runs (or two result trees) side by side."""

from __future__ import annotations

import argparse

from clothreg.commands.arguments import NONNEGATIVE, add_command, add_output_file
from clothreg.errors import ClothregError, ConfigError

DESCRIPTION = """\
Compare two runs. A and B are MLflow run ids, or config names (smoke, demo, full, paper,
or any config's `run:`), which stand for the latest finished run of every stage and
garment of that config (by the tags clothreg.config / clothreg.stage / clothreg.garment).
Prints, per stage and garment, the parameters that differ and the metrics side by side.
With --outputs, A and B are two results/<run>/ folders instead: every file that differs
is listed (exit status 1 when any does)."""


def register(sub: argparse._SubParsersAction) -> None:
    parser = add_command(sub, "compare", run_compare,
                         "compare two MLflow runs (or two result trees)", DESCRIPTION)
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("a", help="run id or config name (with --outputs: a results folder)")
    parser.add_argument("b", help="run id or config name (with --outputs: a results folder)")
    parser.add_argument("--tracking-uri", help="MLflow store of A (and of B unless "
                        "--tracking-uri-b); default $MLFLOW_TRACKING_URI, else "
                        "results/<config>/mlflow.db of the working directory")
    parser.add_argument("--tracking-uri-b", help="MLflow store of B, when it is another one")
    parser.add_argument("--stage", action="append", default=[],
                        help="only this stage (repeatable)")
    parser.add_argument("--garment", action="append", default=[],
                        help="only this garment (repeatable)")
    parser.add_argument("--all-params", action="store_true",
                        help="list every parameter, not only those that differ")
    add_output_file(parser, "--csv", (".csv",), "also write the table as CSV",
                    required=False)
    parser.add_argument("--outputs", action="store_true",
                        help="compare two result folders file by file instead")
    parser.add_argument("--rtol", type=NONNEGATIVE, default=0.0,
                        help="--outputs: relative float tolerance (default 0: bit for bit)")
    parser.add_argument("--atol", type=NONNEGATIVE, default=0.0,
                        help="--outputs: absolute float tolerance (default 0)")


def run_compare(args: argparse.Namespace) -> None:
    from clothreg.compare.outputs import Tolerance, diff_outputs
    from clothreg.compare.runs import compare_runs, comparison_table, format_comparison

    if args.outputs:
        if args.csv:
            raise ConfigError("--csv: writes the table of two MLflow runs; --outputs "
                              "compares files and has no table")
        tol = Tolerance(rtol=args.rtol, atol=args.atol,
                        pixel=0 if args.rtol == args.atol == 0 else 1)
        diffs = diff_outputs(args.a, args.b, tol)
        for line in diffs:
            print(line)
        if diffs:
            raise ClothregError(f"{len(diffs)} file(s) differ between {args.a} and {args.b}")
        print(f"{args.a} and {args.b}: no differences")
        return
    pairs, only_a, only_b = compare_runs(
        args.a, args.b, args.tracking_uri, args.tracking_uri_b, args.stage, args.garment)
    if not pairs:
        raise ClothregError(f"no stage/garment is in both {args.a} and {args.b}")
    print(format_comparison(pairs, only_a, only_b, args.all_params), end="")
    if args.csv:
        from clothreg.atomic import atomic_path

        with atomic_path(args.csv) as tmp:
            comparison_table(pairs, args.all_params).to_csv(tmp, index=False)
