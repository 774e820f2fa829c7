"""MLflow runs side by side.

A run is named by its MLflow run id, or by a config name (``smoke``, ``demo``, ...),
which stands for the latest finished run of every (stage, garment) of that config, found
through the tags that :func:`clothreg.tracking.start_run` sets (``clothreg.config``,
``clothreg.stage``, ``clothreg.garment``, ``clothreg.git_commit``).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from clothreg.errors import InputError

RUN_ID = re.compile(r"^[0-9a-f]{32}$")
TAG_CONFIG = "clothreg.config"
TAG_STAGE = "clothreg.stage"
TAG_GARMENT = "clothreg.garment"
TAG_COMMIT = "clothreg.git_commit"


@dataclass(frozen=True)
class RunInfo:
    """The parts of an MLflow run that a comparison shows."""

    run_id: str
    config: str
    stage: str
    garment: str
    commit: str
    status: str
    start_time: int
    params: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)

    @property
    def key(self) -> tuple[str, str]:
        return self.stage, self.garment

    @classmethod
    def from_mlflow(cls, run: Any) -> RunInfo:
        tags = run.data.tags
        return cls(run_id=run.info.run_id, config=tags.get(TAG_CONFIG, ""),
                   stage=tags.get(TAG_STAGE, ""), garment=tags.get(TAG_GARMENT, ""),
                   commit=tags.get(TAG_COMMIT, tags.get("mlflow.source.git.commit", "")),
                   status=run.info.status, start_time=int(run.info.start_time or 0),
                   params=dict(run.data.params), metrics=dict(run.data.metrics))


def default_uri(ref: str, cwd: str | os.PathLike[str] = ".") -> str:
    """Where the runs of ``ref`` are stored when no ``--tracking-uri`` is given.

    ``$MLFLOW_TRACKING_URI``, else ``results/<config>/mlflow.db`` of the working directory
    (where ``snakemake`` ran); for a run id, the one ``results/*/mlflow.db`` of the
    working directory that holds it is found by :func:`resolve_runs`.
    """
    return environment_uri() or f"sqlite:///{Path(cwd).resolve() / 'results' / ref / 'mlflow.db'}"


def environment_uri() -> str | None:
    """``$MLFLOW_TRACKING_URI``, checked as a store to read, if set."""
    from clothreg import tracking

    return tracking.environment_uri(must_exist=True)


def _client(uri: str) -> Any:
    from mlflow.tracking import MlflowClient

    from clothreg.tracking import check_sqlite_store

    # MLflow would silently turn a missing or empty file into a new store.
    check_sqlite_store(uri, must_exist=True)
    return MlflowClient(tracking_uri=uri)


def _runs_of_config(client: Any, config: str, uri: str) -> list[RunInfo]:
    experiment = client.get_experiment_by_name(f"clothreg-{config}")
    if experiment is None:
        raise InputError(f"{uri}: no experiment clothreg-{config} (is '{config}' a config's "
                         "run name, or a run id?)")
    runs = client.search_runs([experiment.experiment_id],
                              filter_string=f"tags.`{TAG_CONFIG}` = '{config}'",
                              order_by=["attributes.start_time DESC"], max_results=50000)
    latest: dict[tuple[str, str], RunInfo] = {}
    for run in map(RunInfo.from_mlflow, runs):
        best = latest.get(run.key)
        # The newest finished run wins; an unfinished one (killed job) only when no
        # finished run of that stage and garment exists.
        if best is None or (best.status != "FINISHED" and run.status == "FINISHED"):
            latest[run.key] = run
    if not latest:
        raise InputError(f"{uri}: experiment clothreg-{config} has no runs")
    return sorted(latest.values(), key=lambda r: r.key)


def _run_by_id(run_id: str, uri: str | None, cwd: str | os.PathLike[str]) -> RunInfo:
    from mlflow.exceptions import MlflowException

    if uri:
        candidates = [uri]
    elif env_uri := environment_uri():  # checked once: it reads the store's header
        candidates = [env_uri]
    else:
        candidates = [f"sqlite:///{db.resolve()}"
                      for db in sorted(Path(cwd).glob("results/*/mlflow.db"))]
    for candidate in candidates:
        try:
            return RunInfo.from_mlflow(_client(candidate).get_run(run_id))
        except (MlflowException, InputError):
            continue
    where = ", ".join(candidates) or f"{Path(cwd).resolve()}/results/*/mlflow.db (none found)"
    raise InputError(f"run {run_id} not found in {where}; give --tracking-uri")


def resolve_runs(ref: str, uri: str | None = None,
                 cwd: str | os.PathLike[str] = ".") -> list[RunInfo]:
    """The runs that ``ref`` (a run id or a config name) stands for."""
    if RUN_ID.match(ref):
        return [_run_by_id(ref, uri, cwd)]
    uri = uri or default_uri(ref, cwd)
    return _runs_of_config(_client(uri), ref, uri)


def pair_runs(a: Sequence[RunInfo], b: Sequence[RunInfo]) -> tuple[
        list[tuple[RunInfo, RunInfo]], list[RunInfo], list[RunInfo]]:
    """Match runs by (stage, garment); two single runs always pair.

    Returns the pairs, the runs only in ``a`` and those only in ``b``.
    """
    if len(a) == 1 and len(b) == 1:
        return [(a[0], b[0])], [], []
    by_key = {run.key: run for run in b}
    pairs = [(run, by_key[run.key]) for run in a if run.key in by_key]
    keys_a = {run.key for run in a}
    return (pairs, [run for run in a if run.key not in by_key],
            [run for run in b if run.key not in keys_a])


def comparison_table(pairs: Iterable[tuple[RunInfo, RunInfo]],
                     all_params: bool = False) -> pd.DataFrame:
    """One row per (pair, parameter or metric): columns stage, garment, kind, name, a, b, delta.

    Parameters are listed only where they differ (all of them with ``all_params``);
    metrics always, with ``delta = b - a``.
    """
    rows = []
    for run_a, run_b in pairs:
        where = {"stage": run_a.stage or run_b.stage, "garment": run_a.garment or run_b.garment}
        for name in sorted(set(run_a.params) | set(run_b.params)):
            pa, pb = run_a.params.get(name), run_b.params.get(name)
            if all_params or pa != pb:
                rows.append({**where, "kind": "param", "name": name, "a": pa, "b": pb,
                             "delta": None})
        for name in sorted(set(run_a.metrics) | set(run_b.metrics)):
            ma, mb = run_a.metrics.get(name), run_b.metrics.get(name)
            delta = mb - ma if ma is not None and mb is not None else None
            rows.append({**where, "kind": "metric", "name": name, "a": ma, "b": mb,
                         "delta": delta})
    return pd.DataFrame(rows, columns=["stage", "garment", "kind", "name", "a", "b", "delta"])


def _fmt(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def _describe(run: RunInfo) -> str:
    return (f"{run.run_id}  config={run.config or '?'}  commit={run.commit[:12] or '?'}  "
            f"status={run.status}")


def format_comparison(pairs: Sequence[tuple[RunInfo, RunInfo]], only_a: Sequence[RunInfo] = (),
                      only_b: Sequence[RunInfo] = (), all_params: bool = False) -> str:
    """The text ``clothreg compare`` prints: per (stage, garment), params that differ and
    metrics side by side."""
    lines = []
    table = comparison_table(pairs, all_params)
    for run_a, run_b in pairs:
        stage, garment = run_a.stage or run_b.stage, run_a.garment or run_b.garment
        lines += [f"== {stage}" + (f" / {garment}" if garment else "") + " ==",
                  f"  a: {_describe(run_a)}", f"  b: {_describe(run_b)}"]
        rows = table[(table.stage == stage) & (table.garment == garment)]
        if len(pairs) == 1:
            rows = table
        for kind, title in (("param", "params" if all_params else "params that differ"),
                            ("metric", "metrics")):
            part = rows[rows.kind == kind]
            if part.empty:
                lines.append(f"  {title}: none")
                continue
            width = max(len(title), *(len(n) for n in part.name))
            lines.append(f"  {title:<{width}}  {'a':>14}  {'b':>14}  {'b - a':>12}")
            for row in part.itertuples():
                lines.append(f"  {row.name:<{width}}  {_fmt(row.a):>14}  {_fmt(row.b):>14}  "
                             f"{_fmt(row.delta):>12}")
        lines.append("")
    for side, runs in (("a", only_a), ("b", only_b)):
        for run in runs:
            lines.append(f"only in {side}: {run.stage}"
                         + (f" / {run.garment}" if run.garment else "") + f"  ({run.run_id})")
    return "\n".join(lines).rstrip() + "\n"


def compare_runs(ref_a: str, ref_b: str, uri_a: str | None = None, uri_b: str | None = None,
                 stages: Sequence[str] = (), garments: Sequence[str] = (),
                 cwd: str | os.PathLike[str] = ".") -> tuple[
                     list[tuple[RunInfo, RunInfo]], list[RunInfo], list[RunInfo]]:
    """Resolve both sides (``uri_b`` defaults to ``uri_a``), filter, and pair them."""
    def keep(run: RunInfo) -> bool:
        return (not stages or run.stage in stages) and (not garments or run.garment in garments)

    from clothreg.tracking import store_uri

    uri_a = uri_a and store_uri(uri_a, "--tracking-uri", must_exist=True)
    uri_b = uri_b and store_uri(uri_b, "--tracking-uri-b", must_exist=True)

    runs_a = [r for r in resolve_runs(ref_a, uri_a, cwd) if keep(r)]
    runs_b = [r for r in resolve_runs(ref_b, uri_b or uri_a, cwd) if keep(r)]
    if not runs_a or not runs_b:
        raise InputError("no runs left to compare after --stage/--garment filtering")
    return pair_runs(runs_a, runs_b)
