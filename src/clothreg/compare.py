"""Comparing runs: MLflow runs side by side, and two result trees file by file.

MLflow side: a run is named by its MLflow run id, or by a config name (``smoke``,
``demo``, ...), which stands for the latest finished run of every (stage, garment) of that
config, found through the tags that :func:`clothreg.tracking.start_run` sets
(``clothreg.config``, ``clothreg.stage``, ``clothreg.garment``, ``clothreg.git_commit``).

Output side: :func:`diff_outputs` walks two ``results/<run>/`` folders and reports every
file that is missing on one side or whose content differs (arrays, tables, JSON, images,
text; exactly, or within a float tolerance). Logs, the MLflow store and values that are
wall-clock measurements (keys such as ``wall_s``, ``elapsed``, ``timestamp``) are left out:
they differ between two runs by nature.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from clothreg.errors import InputError

RUN_ID = re.compile(r"^[0-9a-f]{32}$")
TAG_CONFIG = "clothreg.config"
TAG_STAGE = "clothreg.stage"
TAG_GARMENT = "clothreg.garment"
TAG_COMMIT = "clothreg.git_commit"


# --------------------------------------------------------------------------- MLflow runs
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
    if os.environ.get("MLFLOW_TRACKING_URI"):
        return os.environ["MLFLOW_TRACKING_URI"]
    return f"sqlite:///{Path(cwd).resolve() / 'results' / ref / 'mlflow.db'}"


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
    elif os.environ.get("MLFLOW_TRACKING_URI"):
        candidates = [os.environ["MLFLOW_TRACKING_URI"]]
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

    runs_a = [r for r in resolve_runs(ref_a, uri_a, cwd) if keep(r)]
    runs_b = [r for r in resolve_runs(ref_b, uri_b or uri_a, cwd) if keep(r)]
    if not runs_a or not runs_b:
        raise InputError("no runs left to compare after --stage/--garment filtering")
    return pair_runs(runs_a, runs_b)


# --------------------------------------------------------------------------- result trees
# Never compared: logs, the MLflow store and its artifacts, lock and temporary files.
IGNORED_PARTS = {"logs", "mlartifacts", ".snakemake", "__pycache__", "benchmarks"}
IGNORED_NAMES = re.compile(r"(^mlflow\.db.*|\.lock$|\.log$|\.html$|^\.)")
# Keys/columns holding measurements of the machine rather than results.
VOLATILE_KEY = re.compile(
    r"(wall|elapsed|duration|timestamp|seconds|per_second|per_sec|throughput|peak_mem|"
    r"hostname|run_id|runtime|(^|[._])(time|date|host|pid|created|started|finished)$|"
    r"_s$|_sec$|_ms$|"
    # Checksums of files that are compared themselves: they change with the timings
    # written inside those files (a bundle's sha256 of its models' config.json).
    r"^sha256$)", re.IGNORECASE)
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}
TEXT_SUFFIXES = {".obj", ".txt", ".yaml", ".yml", ".md", ".ply", ".mtl"}
TABLE_SUFFIXES = {".csv": ",", ".tsv": "\t"}
# torch checkpoints: compared by content, since every torch.save writes a random
# serialization id into the archive (the bytes of two identical saves differ).
TORCH_SUFFIXES = {".pt", ".pth", ".ckpt"}


@dataclass(frozen=True)
class Tolerance:
    """Float tolerance of a comparison; ``Tolerance()`` = bit for bit."""

    rtol: float = 0.0
    atol: float = 0.0
    # Images: largest allowed per-pixel difference (0..255) when not exact.
    pixel: int = 0

    @property
    def exact(self) -> bool:
        return self.rtol == 0.0 and self.atol == 0.0 and self.pixel == 0


def _tracked_files(root: Path) -> set[str]:
    files = set()
    for path in root.rglob("*"):
        rel = path.relative_to(root)
        if (path.is_file() and not IGNORED_PARTS.intersection(rel.parts[:-1])
                and not IGNORED_NAMES.search(rel.name)):
            files.add(rel.as_posix())
    return files


def _arrays_differ(a: np.ndarray, b: np.ndarray, tol: Tolerance) -> str | None:
    if a.shape != b.shape or a.dtype != b.dtype:
        return f"shape/dtype {a.shape} {a.dtype} vs {b.shape} {b.dtype}"
    if a.dtype.kind in "fc" and not tol.exact:
        close = np.isclose(a, b, rtol=tol.rtol, atol=tol.atol, equal_nan=True)
        if not close.all():
            err = np.abs(a.astype(np.float64) - b.astype(np.float64))
            return f"{(~close).sum()} of {a.size} values differ (max abs {np.nanmax(err):.3g})"
        return None
    same = np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
    if not same:
        if a.dtype.kind in "biufc":
            err = np.abs(a.astype(np.float64) - b.astype(np.float64))
            return f"{int((a != b).sum())} of {a.size} values differ (max abs {np.nanmax(err):.3g})"
        return f"{int((a != b).sum())} of {a.size} values differ"
    return None


def _values_differ(a: Any, b: Any, tol: Tolerance, where: str = "") -> str | None:
    """Recursive comparison of JSON-like values, skipping volatile keys."""
    if isinstance(a, dict) and isinstance(b, dict):
        keys = {k for k in set(a) | set(b) if not VOLATILE_KEY.search(str(k))}
        for key in sorted(keys, key=str):
            if key not in a or key not in b:
                return f"{where}{key}: only on one side"
            diff = _values_differ(a[key], b[key], tol, f"{where}{key}.")
            if diff:
                return diff
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where.rstrip('.')}: length {len(a)} vs {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            diff = _values_differ(x, y, tol, f"{where}{i}.")
            if diff:
                return diff
        return None
    if hasattr(a, "detach") and hasattr(b, "detach"):  # torch tensors
        diff = _arrays_differ(a.detach().cpu().numpy(), b.detach().cpu().numpy(), tol)
        return f"{where.rstrip('.')}: {diff}" if diff else None
    numbers = (int, float)
    if (isinstance(a, numbers) and isinstance(b, numbers) and not isinstance(a, bool)
            and not isinstance(b, bool)):
        if a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a)
                      and math.isnan(b)):
            return None
        if not tol.exact and math.isclose(a, b, rel_tol=tol.rtol, abs_tol=tol.atol):
            return None
        return f"{where.rstrip('.')}: {a!r} vs {b!r}"
    return None if a == b else f"{where.rstrip('.')}: {a!r} vs {b!r}"


def _tables_differ(a: pd.DataFrame, b: pd.DataFrame, tol: Tolerance) -> str | None:
    cols_a = [c for c in a.columns if not VOLATILE_KEY.search(str(c))]
    cols_b = [c for c in b.columns if not VOLATILE_KEY.search(str(c))]
    if cols_a != cols_b:
        return f"columns {cols_a} vs {cols_b}"
    if len(a) != len(b):
        return f"{len(a)} vs {len(b)} rows"
    for col in cols_a:
        x, y = a[col], b[col]
        if pd.api.types.is_numeric_dtype(x) and pd.api.types.is_numeric_dtype(y):
            diff = _arrays_differ(x.to_numpy(), y.to_numpy(), tol)
        else:
            same = x.astype(str).to_numpy() == y.astype(str).to_numpy()
            diff = None if same.all() else f"{(~same).sum()} values differ"
        if diff:
            return f"column {col}: {diff}"
    return None


def _texts_differ(a: str, b: str, tol: Tolerance) -> str | None:
    if a == b:
        return None
    if tol.exact:
        lines_a, lines_b = a.splitlines(), b.splitlines()
        for i, (x, y) in enumerate(zip(lines_a, lines_b, strict=False)):
            if x != y:
                return f"line {i + 1} differs"
        return f"{len(lines_a)} vs {len(lines_b)} lines"
    tokens_a, tokens_b = a.split(), b.split()
    if len(tokens_a) != len(tokens_b):
        return f"{len(tokens_a)} vs {len(tokens_b)} tokens"
    for x, y in zip(tokens_a, tokens_b, strict=True):
        if x == y:
            continue
        try:
            if math.isclose(float(x), float(y), rel_tol=tol.rtol, abs_tol=tol.atol):
                continue
        except ValueError:
            pass
        return f"token {x!r} vs {y!r}"
    return None


def _load_arrays(path: Path) -> dict[str, np.ndarray]:
    if path.suffix == ".npy":
        return {"": np.load(path, allow_pickle=False)}
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    from safetensors.numpy import load_file

    return load_file(path)


def _files_differ(a: Path, b: Path, tol: Tolerance) -> str | None:
    suffix = a.suffix.lower()
    if a.read_bytes() == b.read_bytes():
        return None
    if suffix in {".npy", ".npz", ".safetensors"}:
        arrays_a, arrays_b = _load_arrays(a), _load_arrays(b)
        if sorted(arrays_a) != sorted(arrays_b):
            return f"arrays {sorted(arrays_a)} vs {sorted(arrays_b)}"
        for key in sorted(k for k in arrays_a if not VOLATILE_KEY.search(k)):
            diff = _arrays_differ(arrays_a[key], arrays_b[key], tol)
            if diff:
                return f"{key + ': ' if key else ''}{diff}"
        return None
    if suffix == ".parquet":
        return _tables_differ(pd.read_parquet(a), pd.read_parquet(b), tol)
    if suffix in TABLE_SUFFIXES:
        sep = TABLE_SUFFIXES[suffix]
        return _tables_differ(pd.read_csv(a, sep=sep), pd.read_csv(b, sep=sep), tol)
    if suffix == ".json":
        return _values_differ(json.loads(a.read_text()), json.loads(b.read_text()), tol)
    if suffix in TORCH_SUFFIXES:
        import torch

        return _values_differ(torch.load(a, weights_only=True), torch.load(b, weights_only=True),
                              tol)
    if suffix in IMAGE_SUFFIXES:
        from PIL import Image

        pixels_a = np.asarray(Image.open(a)).astype(np.int16)
        pixels_b = np.asarray(Image.open(b)).astype(np.int16)
        if pixels_a.shape != pixels_b.shape:
            return f"image size {pixels_a.shape} vs {pixels_b.shape}"
        worst = int(np.abs(pixels_a - pixels_b).max())
        return None if worst <= tol.pixel else f"pixels differ by up to {worst}"
    if suffix in TEXT_SUFFIXES:
        return _texts_differ(a.read_text(errors="replace"), b.read_text(errors="replace"), tol)
    return "bytes differ"


def diff_outputs(dir_a: str | os.PathLike[str], dir_b: str | os.PathLike[str],
                 tol: Tolerance = Tolerance()) -> list[str]:
    """Every difference between two result trees, one line each (empty = the same)."""
    root_a, root_b = Path(dir_a), Path(dir_b)
    for root in (root_a, root_b):
        if not root.is_dir():
            raise InputError(f"{root}: not a directory")
    files_a, files_b = _tracked_files(root_a), _tracked_files(root_b)
    diffs = [f"{rel}: only in {root_a}" for rel in sorted(files_a - files_b)]
    diffs += [f"{rel}: only in {root_b}" for rel in sorted(files_b - files_a)]
    for rel in sorted(files_a & files_b):
        try:
            diff = _files_differ(root_a / rel, root_b / rel, tol)
        except (OSError, ValueError) as exc:
            diff = f"cannot compare ({exc})"
        if diff:
            diffs.append(f"{rel}: {diff}")
    return diffs
