"""Wall and CPU time of every stage of a finished run, from Snakemake's per-job benchmarks.

Every rule writes ``results/<run>/benchmarks/<rule>/<job>.tsv`` (Snakemake's `benchmark:`
directive: wall seconds ``s`` and ``cpu_time``). This sums them per rule, so a user on a
slower machine sees where the time goes::

    python -m benchmarks.stage_times results/demo [--markdown]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd


def stage_times(results: Path) -> pd.DataFrame:
    """Rows per rule: jobs, summed wall and CPU minutes, the longest job's wall minutes."""
    rows = []
    for tsv in sorted((results / "benchmarks").rglob("*.tsv")):
        rule = tsv.relative_to(results / "benchmarks").parts[0]
        job = pd.read_csv(tsv, sep="\t").iloc[-1]
        rows.append({"rule": rule, "wall_s": float(job["s"]),
                     "cpu_s": float(job.get("cpu_time", float("nan")))})
    if not rows:
        raise SystemExit(f"{results}: no benchmarks/ (run the workflow first)")
    table = pd.DataFrame(rows)
    summary = table.groupby("rule").agg(jobs=("wall_s", "size"), wall_min=("wall_s", "sum"),
                                        cpu_min=("cpu_s", "sum"), longest_min=("wall_s", "max"))
    summary[["wall_min", "cpu_min", "longest_min"]] /= 60.0
    return summary.sort_values("wall_min", ascending=False).reset_index()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", type=Path, help="results/<run>")
    args = parser.parse_args()
    table = stage_times(args.results)
    total = table[["wall_min", "cpu_min"]].sum()
    lines = ["| stage (rule) | jobs | wall (min, summed) | CPU (min) | longest job (min) |",
             "|---|---:|---:|---:|---:|"]
    lines += [f"| {r.rule} | {r.jobs} | {r.wall_min:.1f} | {r.cpu_min:.1f} | "
              f"{r.longest_min:.1f} |" for r in table.itertuples()]
    lines.append(f"| all | {int(table['jobs'].sum())} | {total['wall_min']:.1f} | "
                 f"{total['cpu_min']:.1f} | |")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
