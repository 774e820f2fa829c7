"""``clothreg compare``: MLflow runs side by side, and result trees file by file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from clothreg import tracking
from clothreg.cli import main
from clothreg.compare.outputs import Tolerance, diff_outputs
from clothreg.compare.runs import compare_runs, comparison_table, resolve_runs
from clothreg.errors import InputError


def log_stage(uri: str, monkeypatch, run: str, stage: str, garment: str | None,
              params: dict, metrics: dict) -> str:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    with tracking.start_run(stage, garment, params=params, run=run) as mlflow:
        mlflow.log_metrics(metrics)
        return mlflow.active_run().info.run_id


@pytest.fixture(scope="module")
def two_stores(tmp_path_factory):
    """Two stores of a config 'tiny': b re-ran with another lr and got other metrics.

    Module-scoped: creating an MLflow SQLite store takes seconds.
    """
    tmp_path = tmp_path_factory.mktemp("stores")
    uri_a = f"sqlite:///{tmp_path / 'a.db'}"
    uri_b = f"sqlite:///{tmp_path / 'b.db'}"
    ids = {}
    with pytest.MonkeyPatch.context() as monkeypatch:
        for uri, lr, loss in ((uri_a, 0.1, 0.5), (uri_b, 0.2, 0.25)):
            ids[uri] = log_stage(uri, monkeypatch, "tiny", "train_prior", "shirt",
                                 {"lr": lr, "steps": 10, "model": {"width": 8}},
                                 {"loss": loss, "iterations": 10})
            log_stage(uri, monkeypatch, "tiny", "normalize", "shirt", {"tol": 1e-3},
                      {"mean_residual_mm": 1.0})
    return uri_a, uri_b, ids


def test_tags_of_every_run(two_stores):
    uri_a, _, _ = two_stores
    runs = resolve_runs("tiny", uri_a)
    assert {r.key for r in runs} == {("train_prior", "shirt"), ("normalize", "shirt")}
    assert all(r.config == "tiny" and r.commit for r in runs)
    assert all(r.commit == tracking.git_commit() for r in runs)


def test_config_names_compare_latest_runs_side_by_side(two_stores):
    uri_a, uri_b, _ = two_stores
    pairs, only_a, only_b = compare_runs("tiny", "tiny", uri_a, uri_b)
    assert len(pairs) == 2 and not only_a and not only_b
    table = comparison_table(pairs)
    train = table[table.stage == "train_prior"].set_index("name")
    # Only the parameter that differs is listed; nested params are flattened.
    assert list(train[train.kind == "param"].index) == ["lr"]
    assert (train.loc["lr", "a"], train.loc["lr", "b"]) == ("0.1", "0.2")
    assert train.loc["loss", "delta"] == pytest.approx(-0.25)
    assert train.loc["iterations", "delta"] == 0
    norm = table[table.stage == "normalize"]
    assert set(norm.kind) == {"metric"}


def test_cli_prints_metrics_side_by_side(two_stores, capsys, tmp_path):
    uri_a, uri_b, ids = two_stores
    csv = tmp_path / "cmp.csv"
    assert main(["compare", "tiny", "tiny", "--tracking-uri", uri_a, "--tracking-uri-b", uri_b,
                 "--stage", "train_prior", "--csv", str(csv)]) == 0
    out = capsys.readouterr().out
    assert "== train_prior / shirt ==" in out and "normalize" not in out
    loss_line = next(line for line in out.splitlines() if line.strip().startswith("loss"))
    assert loss_line.split()[1:] == ["0.5", "0.25", "-0.25"]
    assert pd.read_csv(csv).name.tolist() == ["lr", "iterations", "loss"]
    # Two run ids in two stores pair directly.
    assert main(["compare", ids[uri_a], ids[uri_b], "--tracking-uri", uri_a,
                 "--tracking-uri-b", uri_b]) == 0
    assert ids[uri_a] in capsys.readouterr().out


def test_latest_run_wins_and_run_ids_are_found_in_the_working_directory(
        tmp_path, monkeypatch, capsys):
    db = tmp_path / "results" / "tiny" / "mlflow.db"
    older = log_stage(f"sqlite:///{db}", monkeypatch, "tiny", "metrics", None, {}, {"e_v": 9.0})
    newest = log_stage(f"sqlite:///{db}", monkeypatch, "tiny", "metrics", None, {}, {"e_v": 3.0})
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    # The config name finds results/tiny/mlflow.db below the working directory.
    (run,) = resolve_runs("tiny", cwd=tmp_path)
    assert run.run_id == newest and run.metrics["e_v"] == 3.0
    (run,) = resolve_runs(older, cwd=tmp_path)
    assert run.run_id == older and run.stage == "metrics"
    monkeypatch.chdir(tmp_path)
    assert main(["compare", older, "tiny"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.strip().startswith("e_v"))
    assert line.split()[1:] == ["9", "3", "-6"]


def test_unknown_config_and_missing_store_are_input_errors(two_stores, tmp_path, capsys):
    uri_a, _, _ = two_stores
    with pytest.raises(InputError, match="clothreg-nosuch"):
        resolve_runs("nosuch", uri_a)
    with pytest.raises(InputError, match="no such MLflow store"):
        resolve_runs("tiny", f"sqlite:///{tmp_path / 'absent.db'}")
    assert not (tmp_path / "absent.db").exists()
    assert main(["compare", "tiny", "nosuch", "--tracking-uri", uri_a]) == 1
    assert "nosuch" in capsys.readouterr().err


def write_tree(root, vertices, loss, wall_s=1.0):
    (root / "normalized/g").mkdir(parents=True)
    np.save(root / "normalized/g/vertices.npy", vertices)
    pd.DataFrame({"frame": [0, 1], "e_v": [loss, 2 * loss], "wall_s": [wall_s, wall_s]}) \
        .to_parquet(root / "normalized/g/frames.parquet")
    (root / "normalized/g/meta.json").write_text(json.dumps(
        {"garment": "g", "loss": loss, "elapsed": wall_s}))
    (root / "logs").mkdir()
    (root / "logs/x.log").write_text(f"took {wall_s}")


def test_diff_outputs_exact_tolerant_and_volatile_keys(tmp_path):
    verts = np.random.default_rng(0).normal(size=(2, 5, 3)).astype(np.float32)
    write_tree(tmp_path / "a", verts, 0.5, wall_s=1.0)
    write_tree(tmp_path / "b", verts, 0.5, wall_s=7.0)  # only timings and logs differ
    assert diff_outputs(tmp_path / "a", tmp_path / "b") == []

    write_tree(tmp_path / "c", verts * (1 + 1e-7), 0.5 + 1e-9)
    exact = diff_outputs(tmp_path / "a", tmp_path / "c")
    assert {d.split(":")[0] for d in exact} == {"normalized/g/vertices.npy",
                                                "normalized/g/frames.parquet",
                                                "normalized/g/meta.json"}
    loose = Tolerance(rtol=1e-5, atol=1e-6)
    assert diff_outputs(tmp_path / "a", tmp_path / "c", loose) == []

    write_tree(tmp_path / "d", verts, 0.6)
    (tmp_path / "d/extra.npy").write_bytes((tmp_path / "d/normalized/g/vertices.npy").read_bytes())
    diffs = diff_outputs(tmp_path / "a", tmp_path / "d", loose)
    assert any(d.startswith("extra.npy: only in") for d in diffs)
    assert any("frames.parquet: column e_v" in d for d in diffs)
    assert any("meta.json: loss" in d for d in diffs)


def test_where_a_killed_training_resumed_is_not_a_result(tmp_path):
    """A prior resumed from its step-20 checkpoint is the uninterrupted one bit for bit;
    only its record of the resumption differs (the kill-and-resume test hits it when the
    kill lands in a training)."""
    for name, resumed, steps in (("a", None, 40), ("b", 20, 40), ("c", 20, 30)):
        (tmp_path / name / "prior").mkdir(parents=True)
        (tmp_path / name / "prior/config.json").write_text(json.dumps(
            {"training": {"steps": steps, "resumed_from": resumed}}))
    assert diff_outputs(tmp_path / "a", tmp_path / "b") == []
    assert diff_outputs(tmp_path / "a", tmp_path / "c") != []


def test_checksums_of_files_compared_themselves_are_not_results(tmp_path):
    """A bundle's sha256 of its models' config.json changes with the timings inside it;
    the config.json files themselves are compared (timings skipped)."""
    import json

    for name, digest, loss in (("a", "1f", 0.5), ("b", "2e", 0.5), ("c", "1f", 0.6)):
        (tmp_path / name / "prior").mkdir(parents=True)
        (tmp_path / name / "bundle.json").write_text(json.dumps(
            {"garment": "g", "sha256": {"prior/config.json": digest}}))
        (tmp_path / name / "prior/config.json").write_text(json.dumps({"loss": loss}))
    assert diff_outputs(tmp_path / "a", tmp_path / "b") == []
    assert [d.split(":")[0] for d in diff_outputs(tmp_path / "a", tmp_path / "c")] \
        == ["prior/config.json"]


def write_stage_outputs(root, weights, seconds):
    """A checkpoint, an npz with per-frame timings and a CSV table, as the stages write."""
    import torch

    root.mkdir(parents=True)
    torch.save({"model": {"w": torch.as_tensor(weights)}, "step": 3}, root / "state.pt")
    np.savez(root / "test.npz", targets=weights, seconds=np.full(2, seconds))
    pd.DataFrame({"split": ["int", "ext"], "E_v": weights[:2, 0], "seconds": [seconds] * 2}) \
        .to_csv(root / "eval.csv", index=False)


def test_diff_outputs_reads_checkpoints_npz_and_csv_by_content(tmp_path):
    weights = np.random.default_rng(1).normal(size=(3, 4)).astype(np.float32)
    write_stage_outputs(tmp_path / "a", weights, seconds=0.1)
    write_stage_outputs(tmp_path / "b", weights, seconds=0.7)
    assert diff_outputs(tmp_path / "a", tmp_path / "b") == []

    changed = weights.copy()
    changed[0, 0] += 1.0
    write_stage_outputs(tmp_path / "c", changed, seconds=0.1)
    diffs = diff_outputs(tmp_path / "a", tmp_path / "c")
    assert {d.split(":")[0] for d in diffs} == {"state.pt", "test.npz", "eval.csv"}
    assert any(d.startswith("state.pt: model.w") for d in diffs)
    assert any(d.startswith("test.npz: targets") for d in diffs)
    assert any(d.startswith("eval.csv: column E_v") for d in diffs)


def test_cli_outputs_exit_status(tmp_path, capsys):
    verts = np.zeros((1, 3, 3), np.float32)
    write_tree(tmp_path / "a", verts, 0.5)
    write_tree(tmp_path / "b", verts, 0.5)
    assert main(["compare", "--outputs", str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    write_tree(tmp_path / "c", verts + 1, 0.5)
    assert main(["compare", "--outputs", str(tmp_path / "a"), str(tmp_path / "c")]) == 1
    assert "vertices.npy" in capsys.readouterr().out


def test_a_plain_path_to_a_store_is_read_as_sqlite(two_stores, tmp_path, capsys, monkeypatch):
    uri_a, _, _ = two_stores
    path = uri_a.removeprefix("sqlite:///")
    monkeypatch.chdir(Path(path).parent)
    assert main(["compare", "tiny", "tiny", "--tracking-uri", Path(path).name]) == 0
    assert "train_prior" in capsys.readouterr().out
    monkeypatch.setenv("MLFLOW_TRACKING_URI", path)
    assert main(["compare", "tiny", "tiny"]) == 0


@pytest.mark.parametrize("uri,words", [
    ("bogus://x", "--tracking-uri bogus://x: not an MLflow store URI"),
    (".", "a folder, not an MLflow store"),
    ("absent.db", "--tracking-uri absent.db: no such MLflow store"),
])
def test_a_tracking_uri_that_is_no_store_is_one_line(tmp_path, capsys, monkeypatch, uri,
                                                     words):
    monkeypatch.chdir(tmp_path)
    assert main(["compare", "tiny", "tiny", "--tracking-uri", uri]) == 1
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    assert main(["compare", "tiny", "tiny"]) == 1
    assert f"MLFLOW_TRACKING_URI {uri}" in capsys.readouterr().err
    assert not (tmp_path / "absent.db").exists()
