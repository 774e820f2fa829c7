"""Spooled MLflow runs (``mlflow.live: false``): recorded by the jobs, written at the end.

A spooled run must reach the store as the live run would have (names, tags, params, metric
steps, artifacts, status); a job killed in the middle leaves nothing to write; a flush cut
off in the middle is safe to repeat; a store that refuses the flush keeps the records.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from clothreg import tracking
from clothreg.cli import main
from clothreg.tracking_spool import RECORD_FILE, RECORD_TAG, SPOOL_ENV, _write_record, flush_spool


def log_stage(stage: str, artifact) -> None:
    """What a training stage logs: params, a curve with steps, a summary, an artifact."""
    with tracking.start_run(stage, "shirt", params={"lr": 0.1, "model": {"width": 8}},
                            run="tiny") as mlflow:
        for step in (10, 20):
            mlflow.log_metrics({"loss": 1.0 / step}, step=step)
        mlflow.log_metric("train_seconds", 3.5)
        mlflow.log_param("device", "cpu")
        mlflow.log_artifact(str(artifact))


def store_runs(uri: str) -> dict:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name("clothreg-tiny")
    runs = {}
    for run in client.search_runs([experiment.experiment_id]):
        history = client.get_metric_history(run.info.run_id, "loss")
        runs[run.info.run_name] = {
            "status": run.info.status, "params": run.data.params,
            "metrics": run.data.metrics,
            "loss": sorted((m.step, m.value) for m in history),
            "tags": {k: v for k, v in run.data.tags.items() if k.startswith("clothreg.")
                     and k != RECORD_TAG},
            "artifacts": sorted(a.path for a in client.list_artifacts(run.info.run_id)),
            "times": (run.info.start_time, run.info.end_time)}
    return runs


@pytest.fixture(scope="module")
def live_and_spooled(tmp_path_factory):
    """The same stage logged live into one store and spooled, then flushed, into another.
    Module-scoped: an MLflow SQLite store takes seconds to make."""
    tmp = tmp_path_factory.mktemp("stores")
    artifact = tmp / "summary.md"
    artifact.write_text("loss 0.05\n")
    uris = {kind: f"sqlite:///{tmp / kind / 'mlflow.db'}" for kind in ("live", "spooled")}
    spool = tmp / "spooled" / "mlflow_spool"
    with pytest.MonkeyPatch.context() as monkeypatch:
        monkeypatch.setenv("MLFLOW_TRACKING_URI", uris["live"])
        log_stage("train_prior", artifact)
        monkeypatch.setenv("MLFLOW_TRACKING_URI", uris["spooled"])
        monkeypatch.setenv(SPOOL_ENV, str(spool))
        log_stage("train_prior", artifact)
        artifact.write_text("replaced after logging\n")  # the record keeps what was logged
        records = sorted(spool.glob(f"*/{RECORD_FILE}"))
        with pytest.raises(RuntimeError), tracking.start_run("register", "shirt", run="tiny"):
            raise RuntimeError("the stage failed")
        written = flush_spool(spool)
    return {"uris": uris, "spool": spool, "records": records, "written": written,
            "live": store_runs(uris["live"]), "spooled": store_runs(uris["spooled"])}


def test_spooled_run_reaches_the_store_as_the_live_one(live_and_spooled):
    live = live_and_spooled["live"]["train_prior/shirt"]
    spooled = live_and_spooled["spooled"]["train_prior/shirt"]
    assert len(live_and_spooled["records"]) == 1
    assert spooled["status"] == live["status"] == "FINISHED"
    for key in ("params", "metrics", "loss", "tags", "artifacts"):
        assert spooled[key] == live[key], key
    assert spooled["loss"] == [(10, 0.1), (20, 0.05)]
    assert spooled["params"]["model.width"] == "8" and spooled["params"]["device"] == "cpu"
    start, end = spooled["times"]
    assert start is not None and end is not None and start <= end


def test_spooled_artifact_is_the_logged_content(live_and_spooled):
    from mlflow.artifacts import download_artifacts
    from mlflow.tracking import MlflowClient

    uri = live_and_spooled["uris"]["spooled"]
    client = MlflowClient(uri)
    run = next(r for r in client.search_runs(
        [client.get_experiment_by_name("clothreg-tiny").experiment_id])
        if r.info.run_name == "train_prior/shirt")
    path = download_artifacts(run_id=run.info.run_id, artifact_path="summary.md",
                              tracking_uri=uri)
    assert Path(path).read_text() == "loss 0.05\n"


def test_failed_stage_is_written_as_failed_and_the_spool_emptied(live_and_spooled):
    assert live_and_spooled["written"] == 2
    assert live_and_spooled["spooled"]["register/shirt"]["status"] == "FAILED"
    assert not list(live_and_spooled["spool"].glob(f"*/{RECORD_FILE}"))


def test_killed_job_leaves_nothing_to_flush_and_a_cut_off_flush_repeats(tmp_path, monkeypatch):
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    spool = tmp_path / "mlflow_spool"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv(SPOOL_ENV, str(spool))
    with tracking.start_run("normalize", "shirt", run="tiny") as mlflow:
        mlflow.log_metric("iterations", 3)
    (spool / "killed").mkdir()  # a job killed before its block ended: no record.json
    (record_file,) = spool.glob(f"*/{RECORD_FILE}")
    record = json.loads(record_file.read_text())
    # A flush cut off after it made the run: its record is still spooled.
    import mlflow as mlflow_module

    with tracking.store_session(uri):
        experiment = tracking.ensure_experiment(mlflow_module, uri, "clothreg-tiny")
    client = MlflowClient(uri)
    _write_record(client, experiment, record, record_file.parent / "artifacts")
    assert flush_spool(spool) == 1
    runs = client.search_runs([experiment], filter_string=f"tags.`{RECORD_TAG}` = '{record['id']}'")
    assert len(runs) == 1 and runs[0].data.metrics == {"iterations": 3.0}
    assert (spool / "killed").is_dir() and not record_file.exists()


def test_broken_store_refused_in_one_line_and_records_kept(tmp_path, monkeypatch, capsys):
    db = tmp_path / "mlflow.db"
    spool = tmp_path / "mlflow_spool"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{db}")
    monkeypatch.setenv(SPOOL_ENV, str(spool))
    with tracking.start_run("normalize", "shirt", run="tiny") as mlflow:
        mlflow.log_metric("iterations", 3)
    db.write_text("not a database")  # broken after the job ran, before the flush
    assert main(["flush-tracking", "--spool", str(spool)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(db) in err[0] and "not an SQLite database" in err[0]
    assert len(list(spool.glob(f"*/{RECORD_FILE}"))) == 1
    assert db.read_text() == "not a database"


def test_foreign_record_refused_in_one_line_and_nothing_removed(tmp_path, monkeypatch, capsys):
    spool = tmp_path / "mlflow_spool"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    monkeypatch.setenv(SPOOL_ENV, str(spool))
    with tracking.start_run("normalize", "shirt", run="tiny") as mlflow:
        mlflow.log_metric("iterations", 3)
    foreign = spool / "user_folder" / RECORD_FILE  # not written by spooled_run
    foreign.parent.mkdir()
    foreign.write_text(json.dumps({"status": "mine"}))
    assert main(["flush-tracking", "--spool", str(spool)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(foreign) in err[0] and "not a run" in err[0]
    assert foreign.read_text() == json.dumps({"status": "mine"})
    assert len(list(spool.glob(f"*/{RECORD_FILE}"))) == 2
