"""The one MLflow helper every stage uses to open a run.

Tracking URI: ``mlflow.tracking_uri`` of the config (exported by the Snakefile as
``MLFLOW_TRACKING_URI``), else the ``MLFLOW_TRACKING_URI`` of the environment, else a
SQLite store ``results/<run>/mlflow.db`` (the workflow's results folder; for an ad-hoc
command, ``./results/adhoc/mlflow.db`` under the working directory, never inside the
package). Every run is tagged with the config name,
the stage, the garment and the git commit, so runs can be compared (``clothreg compare``).
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import os
import re
import subprocess
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from clothreg.config import Settings
from clothreg.errors import ConfigError, InputError
from clothreg.tracking_spool import spool_folder, spooled_run

RUN_ENV = "CLOTHREG_RUN"
TRACKING_ENV = "MLFLOW_TRACKING_URI"
RESULTS_ENV = "CLOTHREG_RESULTS"
REPO_ROOT = Path(__file__).resolve().parents[2]
SQLITE_HEADER = b"SQLite format 3\x00"


@dataclass(frozen=True)
class MlflowSettings(Settings):
    """The ``mlflow`` block."""

    BLOCK: ClassVar[str] = "mlflow"

    tracking_uri: str | None = None  # None: $MLFLOW_TRACKING_URI or results/<run>/mlflow.db
    # False: the workflow's jobs spool their runs and its end writes them (clothreg.tracking_spool)
    live: bool = False

    def check_values(self, where: str) -> None:
        if self.tracking_uri:  # what the workflow exports as $MLFLOW_TRACKING_URI
            try:
                store_uri(self.tracking_uri, f"{where}.tracking_uri")
            except InputError as exc:
                raise ConfigError(str(exc)) from None


def run_name() -> str:
    """The config's run name (``smoke``, ``demo``, ...) exported by the workflow."""
    return os.environ.get(RUN_ENV, "adhoc")


def default_tracking_uri(run: str) -> str:
    results = Path(os.environ.get(RESULTS_ENV) or Path.cwd() / "results" / run).resolve()
    return f"sqlite:///{results / 'mlflow.db'}"


def tracking_uri(run: str | None = None) -> str:
    return environment_uri() or default_tracking_uri(run or run_name())


@functools.cache
def git_commit() -> str:
    try:
        commit = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"],
                                capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain",
                                "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return os.environ.get("CLOTHREG_GIT_COMMIT", "unknown")
    return commit + ("-dirty" if dirty else "")


def _sqlite_problem(db: Path, must_exist: bool) -> str | None:
    """What is wrong with ``db`` as an SQLite store, or None. MLflow makes a missing
    database and :func:`_store_lock` its folders; with ``must_exist`` (a store to read) a
    missing or empty one is refused, as MLflow would quietly make a new, empty store."""
    if db.is_dir():
        return "a folder, not an MLflow store (give its database, e.g. results/<run>/mlflow.db)"
    if not db.exists():
        if must_exist:
            return ("no such MLflow store (a path names an SQLite file, e.g. "
                    "results/<run>/mlflow.db)")
        folder = next(p for p in db.absolute().parents if p.exists())
        if not folder.is_dir():
            return f"{folder} is a file, so the store cannot be made below it"
        if not os.access(folder, os.W_OK | os.X_OK):
            return f"{folder} is not writable, so the store cannot be made there"
        return None
    try:
        with open(db, "rb") as fh:
            header = fh.read(len(SQLITE_HEADER))
    except OSError as exc:
        return f"cannot read the MLflow store ({exc.strerror})"
    if not header:
        return "no MLflow store there (an empty file)" if must_exist else None
    if header != SQLITE_HEADER:
        return "not an SQLite database, so not an MLflow store"
    return None


def _meant_absolute(path: str) -> str | None:
    """Why ``sqlite:///<path>`` is taken for ``sqlite:////<path>``, or None. SQLAlchemy reads
    sqlite:///home/me/mlflow.db as home/me/mlflow.db below the working folder, where MLflow
    would quietly make a new store: a relative path whose first folder is missing here but
    is one of / is that slip. ``./`` says a relative one is meant."""
    parts = Path(path).parts
    if path.startswith("./") or len(parts) < 2 or Path(parts[0]).exists() \
            or not (Path("/") / parts[0]).is_dir():
        return None
    return (f"names {path} below the working folder {Path.cwd()}, which has no {parts[0]}/: "
            f"for /{path} write sqlite:////{path} (four slashes), for a new ./{parts[0]}/ "
            f"sqlite:///./{path}")


def check_sqlite_store(uri: str, must_exist: bool = False, label: str | None = None) -> None:
    """Refuse a ``sqlite:///`` store that is a folder or another kind of file, or one that
    cannot be made; with ``must_exist`` also a missing or empty one. The error starts with
    ``label`` (default: the database's path)."""
    if not uri.startswith("sqlite:///"):
        return
    path = uri.removeprefix("sqlite:///")
    db = Path(path)
    problem = _meant_absolute(path) or _sqlite_problem(db, must_exist)
    if problem:
        raise InputError(f"{label or db}: {problem}")


# Schemes of the stores MLflow reads (its tracking and model-registry stores); another one
# is an UnsupportedModelRegistryStoreURIException traceback deep inside MLflow.
STORE_SCHEMES = ("sqlite", "file", "http", "https", "postgresql", "mysql", "mssql",
                 "databricks")


def store_uri(uri: str, where: str, must_exist: bool = False) -> str:
    """A tracking URI that the user gave, checked before any work: the one check of
    ``$MLFLOW_TRACKING_URI``, the config's ``mlflow.tracking_uri`` and ``compare
    --tracking-uri`` (``where`` names which). ``must_exist``: a store to read.

    A plain path is what a user means by ``sqlite:///<its absolute path>``: MLflow would
    read it as a file store's folder and fail in some 45 lines."""
    scheme = re.match(r"([A-Za-z][A-Za-z0-9+.-]*):", uri)
    if uri == "databricks":  # MLflow's name of a Databricks workspace, not a path
        checked = uri
    elif scheme and len(scheme.group(1)) > 1:  # one letter: a Windows drive, a path
        if scheme.group(1).split("+")[0].lower() not in STORE_SCHEMES:
            raise InputError(f"{where} {uri}: not an MLflow store URI (give sqlite:///PATH.db, "
                             f"http(s)://HOST or another of {', '.join(STORE_SCHEMES)})")
        checked = uri
    else:
        checked = f"sqlite:///{Path(uri).resolve()}"
    check_sqlite_store(checked, must_exist, label=f"{where} {uri}")
    return checked


def environment_uri(must_exist: bool = False) -> str | None:
    """``$MLFLOW_TRACKING_URI``, checked (:func:`store_uri`), if set."""
    uri = os.environ.get(TRACKING_ENV)
    return store_uri(uri, TRACKING_ENV, must_exist) if uri else None


@contextlib.contextmanager
def _store_errors(uri: str) -> Iterator[None]:
    """Errors of a broken store (corrupt database, wrong schema) as :class:`InputError`."""
    import sqlite3

    from mlflow.exceptions import MlflowException
    from sqlalchemy.exc import SQLAlchemyError

    check_sqlite_store(uri)
    try:
        yield
    except (MlflowException, SQLAlchemyError, sqlite3.DatabaseError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{uri.removeprefix('sqlite:///')}: unusable MLflow store ({first})") \
            from exc


@contextlib.contextmanager
def _store_lock(uri: str) -> Iterator[None]:
    """Serialise first-time creation of a SQLite store: parallel jobs would race the schema."""
    if not uri.startswith("sqlite:///"):
        yield
        return
    db = Path(uri.removeprefix("sqlite:///"))
    db.parent.mkdir(parents=True, exist_ok=True)
    with open(f"{db}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _flatten(params: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat


@contextlib.contextmanager
def store_session(uri: str) -> Iterator[None]:
    """The store's errors as :class:`InputError`, with first-time creation serialised."""
    with _store_errors(uri), _store_lock(uri):
        yield


def ensure_experiment(mlflow: Any, uri: str, experiment: str) -> str:
    """The id of ``experiment`` in the store at ``uri``, made if missing (a SQLite store's
    artifacts beside it, in ``mlartifacts/``); call inside :func:`store_session`."""
    mlflow.set_tracking_uri(uri)
    found = mlflow.get_experiment_by_name(experiment)
    if found is not None:
        return found.experiment_id
    location = None
    if uri.startswith("sqlite:///"):
        location = (Path(uri.removeprefix("sqlite:///")).parent / "mlartifacts").as_uri()
    return mlflow.create_experiment(experiment, artifact_location=location)


@contextlib.contextmanager
def start_run(stage: str, garment: str | None = None, params: Mapping[str, Any] | None = None,
              run: str | None = None) -> Iterator[Any]:
    """Open an MLflow run for one stage (and garment); yields the ``mlflow`` module.

    Inside, log with ``mlflow.log_metric``/``log_artifact`` as usual. In a workflow with
    ``mlflow.live: false`` it yields a :class:`~clothreg.tracking_spool.SpooledRun` with the
    same calls instead, written into the store when the workflow ends.
    """
    run = run or run_name()
    uri = tracking_uri(run)
    tags = {"clothreg.config": run, "clothreg.stage": stage,
            "clothreg.garment": garment or "", "mlflow.source.git.commit": git_commit(),
            "clothreg.git_commit": git_commit()}
    name = f"{stage}/{garment}" if garment else stage
    experiment = f"clothreg-{run}"
    logged_params = {k: str(v)[:500] for k, v in _flatten(params or {}).items()}
    spool = spool_folder()
    if spool is not None:
        check_sqlite_store(uri)  # a broken store is refused now, not at the workflow's end
        with spooled_run(spool, uri, experiment, name, tags, logged_params) as recorder:
            yield recorder
        return

    import mlflow  # slow import: only for stages that log

    with store_session(uri):
        ensure_experiment(mlflow, uri, experiment)
        mlflow.set_experiment(experiment)
    with _store_errors(uri):
        active = mlflow.start_run(run_name=name, tags=tags)
        try:
            if logged_params:
                mlflow.log_params(logged_params)
        except BaseException:
            mlflow.end_run("FAILED")
            raise
    # Only the store's own errors are translated; those of the caller's block pass as raised.
    with active:
        yield mlflow
