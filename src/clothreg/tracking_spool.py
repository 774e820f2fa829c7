"""Runs recorded to files while the workflow runs, written into the MLflow store at its end.

Opening the MLflow store costs a job about 6 s of one core (``import mlflow`` and its
SQLAlchemy store, measured on a 2-core EPYC): a third of the smoke run's job time and
several minutes of the demo's. With ``mlflow.live: false`` the workflow points every job at
a spool folder (``CLOTHREG_MLFLOW_SPOOL``); :func:`clothreg.tracking.start_run` then hands
the stage a :class:`SpooledRun`, which takes the calls the stages make on ``mlflow``, and
the workflow's end (``onsuccess``/``onerror`` of the Snakefile, ``clothreg flush-tracking``)
writes every finished record with :func:`flush_spool`: the same run names, tags, params,
metric steps and timestamps, artifacts, status, start and end times.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
import uuid
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

SPOOL_ENV = "CLOTHREG_MLFLOW_SPOOL"
RECORD_FILE = "record.json"
ARTIFACTS = "artifacts"
RECORD_TAG = "clothreg.record_id"  # makes a flush that was cut off safe to repeat
# MLflow's log_batch limits per call.
METRICS_PER_BATCH = 1000
PARAMS_PER_BATCH = 100
RECORD_KEYS = frozenset({"id", "tracking_uri", "experiment", "name", "tags", "params",
                         "metrics", "start_ms", "end_ms", "status"})


def spool_folder() -> Path | None:
    """The spool folder the workflow set for this job, or None (log to the store live)."""
    folder = os.environ.get(SPOOL_ENV)
    return Path(folder) if folder else None


def _now_ms() -> int:
    return int(time.time() * 1000)


class SpooledRun:
    """The ``mlflow`` calls of a stage, recorded instead of sent."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.params: dict[str, str] = {}
        self.metrics: list[list[Any]] = []  # [key, value, timestamp_ms, step]

    def log_param(self, key: str, value: Any) -> None:
        self.params[key] = str(value)

    def log_params(self, params: Mapping[str, Any]) -> None:
        for key, value in params.items():
            self.log_param(key, value)

    def log_metric(self, key: str, value: float, step: int | None = None) -> None:
        self.metrics.append([key, float(value), _now_ms(), int(step or 0)])

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        for key, value in metrics.items():
            self.log_metric(key, value, step)

    def _artifact_dir(self, artifact_path: str | None) -> Path:
        target = self.folder / ARTIFACTS / (artifact_path or "")
        target.mkdir(parents=True, exist_ok=True)
        return target

    def log_artifact(self, local_path: str, artifact_path: str | None = None) -> None:
        source = Path(local_path)
        # A copy, not a link: the record keeps what was logged whatever happens to the file.
        shutil.copy2(source, self._artifact_dir(artifact_path) / source.name)

    def log_artifacts(self, local_dir: str, artifact_path: str | None = None) -> None:
        shutil.copytree(local_dir, self._artifact_dir(artifact_path), dirs_exist_ok=True)


@contextlib.contextmanager
def spooled_run(spool: Path, uri: str, experiment: str, name: str, tags: Mapping[str, str],
                params: Mapping[str, str]) -> Iterator[SpooledRun]:
    """A run recorded under ``spool``; its record is written (atomically) when the block
    ends, FINISHED or FAILED, so a job killed in the middle leaves no record to flush."""
    from clothreg.atomic import save_json  # numpy and pandas: not for the CLI's parser
    folder = spool / uuid.uuid4().hex
    folder.mkdir(parents=True)
    recorder = SpooledRun(folder)
    recorder.log_params(params)
    start = _now_ms()
    status = "FAILED"
    try:
        yield recorder
        status = "FINISHED"
    finally:
        save_json(folder / RECORD_FILE, {
            "id": folder.name, "tracking_uri": uri, "experiment": experiment, "name": name,
            "tags": dict(tags), "params": recorder.params, "metrics": recorder.metrics,
            "start_ms": start, "end_ms": _now_ms(), "status": status})


def pending_records(spool: Path) -> list[Path]:
    """The finished records waiting in ``spool``, oldest first."""
    if not spool.is_dir():
        return []
    return sorted(spool.glob(f"*/{RECORD_FILE}"), key=lambda path: path.stat().st_mtime_ns)


def flush_spool(spool: Path) -> int:
    """Write every finished record of ``spool`` into its MLflow store (each experiment made
    as a live run makes it), remove it, and return how many runs were written."""
    records = [(path, _read_record(path)) for path in pending_records(spool)]
    if not records:
        return 0
    import mlflow
    from mlflow.tracking import MlflowClient

    from clothreg.tracking import ensure_experiment, store_session

    written = 0
    for uri in sorted({record["tracking_uri"] for _, record in records}):
        with store_session(uri):
            client = MlflowClient(uri)
            experiments: dict[str, str] = {}
            for path, record in records:
                if record["tracking_uri"] != uri:
                    continue
                name = record["experiment"]
                if name not in experiments:
                    experiments[name] = ensure_experiment(mlflow, uri, name)
                _write_record(client, experiments[name], record, path.parent / ARTIFACTS)
                shutil.rmtree(path.parent)
                written += 1
    with contextlib.suppress(OSError):  # left where a job is spooling right now
        spool.rmdir()
    return written


def _read_record(path: Path) -> dict[str, Any]:
    """A record :func:`spooled_run` wrote; anything else is refused before the flush writes
    or removes anything (its folder is named by the record's id)."""
    from clothreg.errors import InputError
    from clothreg.io.read import read_json

    record = read_json(path, "spooled MLflow run")
    if (not isinstance(record, dict) or not record.keys() >= RECORD_KEYS
            or record["id"] != path.parent.name):
        raise InputError(f"{path}: not a run that clothreg spooled; nothing was flushed")
    return record


def _write_record(client: Any, experiment_id: str, record: Mapping[str, Any],
                  artifacts: Path) -> None:
    from mlflow.entities import Metric, Param

    # A flush cut off after making this run made it in part: make it again, whole.
    for old in client.search_runs([experiment_id],
                                  filter_string=f"tags.`{RECORD_TAG}` = '{record['id']}'"):
        client.delete_run(old.info.run_id)
    run = client.create_run(experiment_id, start_time=record["start_ms"], run_name=record["name"],
                            tags={**record["tags"], RECORD_TAG: record["id"]})
    run_id = run.info.run_id
    params = [Param(key, value) for key, value in record["params"].items()]
    metrics = [Metric(key, value, timestamp, step)
               for key, value, timestamp, step in record["metrics"]]
    for i in range(0, len(params), PARAMS_PER_BATCH):
        client.log_batch(run_id, params=params[i:i + PARAMS_PER_BATCH])
    for i in range(0, len(metrics), METRICS_PER_BATCH):
        client.log_batch(run_id, metrics=metrics[i:i + METRICS_PER_BATCH])
    if artifacts.is_dir():
        client.log_artifacts(run_id, str(artifacts))
    client.set_terminated(run_id, status=record["status"], end_time=record["end_ms"])
