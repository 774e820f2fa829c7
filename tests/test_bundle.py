"""Garment bundles (export-model) and ``register --model`` on a user's scans."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import trimesh
from conftest import deforming_sequence

from clothreg.cli import main
from clothreg.coarse.settings import InferSettings

SETTINGS = {"sample_steps": 6, "tau": 3, "final_repeats": 1, "batch_frames": 2}
SYNORIM = {"test_passes": 1, "test_iterations": 1}


def surface_scan(vertices: np.ndarray, faces: np.ndarray, count: int = 600, seed: int = 0):
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    points, face = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return points, mesh.face_normals[face]


def write_cloud(path, points, normals=None) -> None:
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, float))
    o3d.io.write_point_cloud(str(path), cloud)


@pytest.fixture(scope="module")
def run_tree(tiny_prior, tmp_path_factory):
    """A finished run's results folder for one garment, ``grid``: normalised data, UV
    maps, splits, training scans, a (random) prior and an untrained SyNoRiM."""
    from clothreg.coarse.settings import SynorimConfig
    from clothreg.coarse.synorim import Synorim
    from clothreg.coarse.train import default_frame, save_model
    from clothreg.dataset import GarmentData, write_garment
    from clothreg.scans import ScanSet, save_scans
    from clothreg.uv.layout import UVLayout, bake_maps

    prior_dir, template = tiny_prior
    run = tmp_path_factory.mktemp("results") / "tiny"
    truth = deforming_sequence(template, n_frames=6).astype(np.float32)
    frames = pd.DataFrame({"frame": range(6), "clip": "c", "subject": "s",
                           "source": [str(i) for i in range(6)]})
    write_garment(run / "normalized/grid", GarmentData(template, truth, frames),
                  extra={"rotations": np.tile(np.eye(3), (6, 1, 1)),
                         "translations": np.zeros((6, 3))})
    (run / "uv/grid").mkdir(parents=True)
    layout = UVLayout.load(prior_dir / "layout.safetensors")
    layout.save(run / "uv/grid/layout.safetensors")
    np.save(run / "uv/grid/maps.npy", bake_maps(layout, truth))
    (run / "splits").mkdir()
    frames.assign(split=["train"] * 4 + ["interpolation"] * 2).to_parquet(
        run / "splits/grid.parquet")
    scans = [surface_scan(v, template.faces, 300, seed=i) for i, v in enumerate(truth[:4])]
    (run / "scans/grid").mkdir(parents=True)
    save_scans(run / "scans/grid/train.npz",
               ScanSet(np.arange(4), np.stack([s[0] for s in scans]).astype(np.float32),
                       np.stack([s[1] for s in scans]).astype(np.float32)))
    shutil.copytree(prior_dir, run / "models/grid/prior")
    center, scale = default_frame(template.vertices)
    torch.manual_seed(0)
    save_model(Synorim(SynorimConfig(n_basis=8, descriptor_dim=8, width=16, layers=2, k=8,
                                     source_points=120, target_points=200, center=center,
                                     scale=scale)), run / "models/grid/synorim", "untrained")
    return run, template, truth


@pytest.fixture(scope="module")
def bundle_dir(run_tree, tmp_path_factory):
    run, _, _ = run_tree
    out = tmp_path_factory.mktemp("bundle") / "grid.clothreg"
    store = out.parent / "mlflow.db"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{store}")
        rc = main(["export-model", "--run", str(run), "--garment", "grid", "--out", str(out),
                   "--settings", json.dumps(SETTINGS), "--synorim", json.dumps(SYNORIM)])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def scan_dir(run_tree, tmp_path_factory):
    """Three scans of test frames, rotated and moved as a capture would place them."""
    _, template, truth = run_tree
    folder = tmp_path_factory.mktemp("scans")
    rotation = trimesh.transformations.rotation_matrix(0.1, [0, 0, 1])[:3, :3]
    for i, frame in enumerate((4, 5, 3)):
        points, normals = surface_scan(truth[frame], template.faces, seed=10 + i)
        write_cloud(folder / f"scan_{i}.ply", points @ rotation.T + [400.0, -100.0, 900.0],
                    normals @ rotation.T)
    return folder


def register_cli(bundle, scan, out, *extra: str) -> int:
    return main(["register", "--model", str(bundle), "--scan", str(scan), "--out", str(out),
                 "--no-progress", *extra])


def error_lines(capsys) -> list[str]:
    return [line for line in capsys.readouterr().err.splitlines() if ": error: " in line]


def test_bundle_round_trip(bundle_dir, run_tree):
    from safetensors.numpy import load_file

    from clothreg.bundle import load_bundle, training_fingerprint
    from clothreg.registration.settings import RegistrationSettings
    from clothreg.template import Template

    run, _, _ = run_tree
    template = Template.from_obj(run / "normalized/grid/template.obj")
    bundle = load_bundle(bundle_dir)
    assert bundle.garment == "grid"
    assert bundle.settings == RegistrationSettings.from_dict(SETTINGS)
    assert bundle.synorim_params == InferSettings(**SYNORIM)
    for name in ("vertices", "faces", "uvs", "face_wedges", "wedge_vertex"):
        np.testing.assert_array_equal(getattr(bundle.template, name), getattr(template, name))
    weights = load_file(str(run / "models/grid/prior/model.safetensors"))
    for key, value in bundle.prior.unet.state_dict().items():
        np.testing.assert_array_equal(value.numpy(), weights[key])
    synorim = load_file(str(run / "models/grid/synorim/model.safetensors"))
    for key, value in bundle.synorim.state_dict().items():
        np.testing.assert_array_equal(value.numpy(), synorim[key])
    assert (bundle.prior.layout.phi != load_bundle(bundle_dir).prior.layout.phi).nnz == 0
    assert bundle.fingerprint == training_fingerprint(run, "grid")
    # The fingerprint is of the training data: other maps give another one.
    maps = np.load(run / "uv/grid/maps.npy")
    np.save(run / "uv/grid/maps.npy", maps * 1.01)
    try:
        assert training_fingerprint(run, "grid") != bundle.fingerprint
    finally:
        np.save(run / "uv/grid/maps.npy", maps)
    files = {p.relative_to(bundle_dir).as_posix() for p in bundle_dir.rglob("*") if p.is_file()}
    assert {p.rsplit(".", 1)[-1] for p in files - {".clothreg-output"}} == {"json",
                                                                           "safetensors"}


def test_a_variant_of_another_prior_is_bundled_with_that_prior(run_tree, tmp_path,
                                                               monkeypatch):
    """``--variant ours_x0`` (``prior: prior_x0``) bundled models/<g>/prior."""
    from clothreg.bundle import BUNDLE_FILE, sha256
    from clothreg.prior.model import build_unet, load_prior, save_prior

    run, _, _ = run_tree
    copy = tmp_path / "tiny"
    shutil.copytree(run, copy, copy_function=os.link)  # hard links: the fixture stays as it is
    x0 = copy / "models/grid/prior_x0"
    shutil.copytree(copy / "models/grid/prior", x0)
    prior = load_prior(x0)
    torch.manual_seed(1)  # other weights than the prior's
    save_prior(x0, build_unet(prior.settings, prior.layout.resolution), prior.settings,
               prior.layout.resolution, fingerprint="untrained")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    out = tmp_path / "grid.clothreg"
    assert main(["export-model", "--run", str(copy), "--garment", "grid", "--out", str(out),
                 "--settings", json.dumps({**SETTINGS, "prior": "prior_x0"}),
                 "--synorim", json.dumps(SYNORIM)]) == 0
    meta = json.loads((out / BUNDLE_FILE).read_text())
    assert meta["registration"]["prior"] == "prior_x0"
    assert meta["sha256"]["prior/model.safetensors"] == sha256(x0 / "model.safetensors")
    assert sha256(x0 / "model.safetensors") != sha256(run / "models/grid/prior/model.safetensors")


@pytest.mark.parametrize("key, value, named, flag", [
    ("coarse", "mean", "coarse method 'mean'", "--coarse"),
    ("coarse", "icp", "coarse method 'icp'", "--coarse"),
    ("keypoints", 8, "keypoints 8", "--keypoints FILE")])
def test_a_variant_of_other_early_targets_is_not_bundled(run_tree, bundle_dir, scan_dir,
                                                         tmp_path, capsys, key, value, named,
                                                         flag):
    """The bundle carries SyNoRiM: a variant of another coarse method (or of ground-truth
    keypoints) registered with SyNoRiM's targets; register --model takes them from --coarse
    or --keypoints."""
    config = tmp_path / "run.yaml"
    config.write_text(json.dumps({
        "run": "tiny", "garments": {"grid": {"source": "simulate", "pattern": "skirt1"}},
        "registration": {"variants": {"ours": {}, "ours_other": {key: value}}}}))
    assert main(["export-model", "--run", str(run_tree[0]), "--garment", "grid", "--out",
                 str(tmp_path / "b"), "--config", str(config), "--variant",
                 "ours_other"]) == 1
    (line,) = error_lines(capsys)
    assert f"registration/variants/ours_other: {named}" in line and flag in line
    settings = json.dumps({key: value})
    assert register_cli(bundle_dir, scan_dir, tmp_path / "r", "--settings", settings) == 1
    (line,) = error_lines(capsys)
    assert f"--settings: variant: {named}" in line and flag in line
    assert not (tmp_path / "b").exists() and not (tmp_path / "r").exists()


def test_bundle_is_the_runs_mlflow_artifact(bundle_dir):
    import mlflow

    mlflow.set_tracking_uri(f"sqlite:///{bundle_dir.parent / 'mlflow.db'}")
    runs = mlflow.search_runs(experiment_names=["clothreg-adhoc"])
    (run_id,) = runs.loc[runs["tags.clothreg.stage"] == "export_model", "run_id"]
    names = {a.path for a in mlflow.MlflowClient().list_artifacts(run_id, "bundle")}
    assert {"bundle/bundle.json", "bundle/prior", "bundle/synorim"} <= names


def edit_meta(bundle: Path, **changes) -> None:
    """bundle.json edited by hand."""
    meta = json.loads((bundle / "bundle.json").read_text())
    (bundle / "bundle.json").write_text(json.dumps({**meta, **changes}))


@pytest.mark.parametrize("damage,words", [
    (lambda b: b.joinpath("prior/model.safetensors").write_bytes(
        b.joinpath("prior/model.safetensors").read_bytes()[:-7] + b"garbage"), "corrupt"),
    (lambda b: b.joinpath("bundle.json").write_text(b.joinpath("bundle.json").read_text()
                                                    .replace('"version": 2', '"version": 9')),
     "version 9"),
    (lambda b: b.joinpath("synorim/config.json").unlink(), "missing"),
    (lambda b: b.joinpath("bundle.json").write_text("{"), "bundle.json"),
    (lambda b: edit_meta(b, sha256="x"), "bundle.json: 'sha256' must be an object"),
    (lambda b: edit_meta(b, sha256={}), "bundle.json: 'sha256' must map"),
    (lambda b: edit_meta(b, seed="1"), "bundle.json: 'seed' must be an integer"),
    (lambda b: edit_meta(b, registration=None), "'registration' must be an object"),
])
def test_damaged_bundle_is_refused(bundle_dir, scan_dir, tmp_path, capsys, damage, words):
    broken = tmp_path / "broken.clothreg"
    shutil.copytree(bundle_dir, broken)
    damage(broken)
    assert register_cli(broken, scan_dir, tmp_path / "out") == 1
    (line,) = error_lines(capsys)
    assert words in line and "Traceback" not in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("settings,words", [
    ('{"device": 3}', "--settings: variant.device: expected a string"),
    ('{"device": ["cpu"]}', "--settings: variant.device: expected a string"),
    ('{"device": "gpu"}', "--settings: variant.device: device 'gpu'"),
])
def test_register_model_checks_its_settings_before_loading(bundle_dir, scan_dir, tmp_path,
                                                           capsys, settings, words):
    assert register_cli(bundle_dir, scan_dir, tmp_path / "out", "--settings", settings) == 1
    (line,) = error_lines(capsys)
    assert words in line
    assert not (tmp_path / "out").exists()


def test_sample_steps_beyond_the_priors_training_are_refused_before_any_work(
        bundle_dir, scan_dir, run_tree, tiny_prior, tmp_path, capsys):
    words = "sample_steps=5000 exceeds the prior's train_timesteps=1000"
    too_many = json.dumps({**SETTINGS, "sample_steps": 5000})
    assert register_cli(bundle_dir, scan_dir, tmp_path / "r", "--settings", too_many) == 1
    assert words in error_lines(capsys)[0]
    assert main(["export-model", "--run", str(run_tree[0]), "--garment", "grid", "--out",
                 str(tmp_path / "b"), "--settings", too_many]) == 1
    assert words in error_lines(capsys)[0]
    assert main(["sample", "--prior", str(tiny_prior[0]), "-n", "1", "--steps", "5000",
                 "--out", str(tmp_path / "s"), "--device", "cpu"]) == 1
    assert "--steps: sample_steps=5000" in error_lines(capsys)[0]
    assert not any((tmp_path / name).exists() for name in "rbs")


def test_a_nan_coarse_mesh_is_refused_before_any_work(bundle_dir, scan_dir, run_tree,
                                                     tmp_path, capsys):
    _, template, truth = run_tree
    vertices = truth[4].copy()
    vertices[0] = np.nan
    trimesh.Trimesh(vertices, template.faces, process=False).export(tmp_path / "nan.ply")
    assert register_cli(bundle_dir, scan_dir, tmp_path / "out", "--coarse",
                        str(tmp_path / "nan.ply")) == 1
    assert "nan.ply: the coarse targets have NaN or inf" in error_lines(capsys)[0]
    assert not (tmp_path / "out").exists()


def test_output_inside_the_scans_or_the_bundle_is_refused(bundle_dir, scan_dir, capsys):
    assert register_cli(bundle_dir, scan_dir, scan_dir / "registered") == 1
    assert "inside the input" in error_lines(capsys)[0]
    assert register_cli(bundle_dir, scan_dir, bundle_dir) == 1
    assert "the output --out is the input --model" in error_lines(capsys)[0]
    assert register_cli(bundle_dir, scan_dir, scan_dir.parent) == 1
    assert "replace the input" in error_lines(capsys)[0]
    assert not (scan_dir / "registered").exists()


def test_register_model_writes_meshes_with_uvs_and_table(bundle_dir, scan_dir, run_tree,
                                                         tmp_path):
    from clothreg.io.obj import read_obj

    _, template, _ = run_tree
    out = tmp_path / "out"
    assert register_cli(bundle_dir, scan_dir, out, "--keep-going") == 0
    table = pd.read_parquet(out / "frames.parquet")
    assert list(table["name"]) == ["scan_0", "scan_1", "scan_2"]
    assert list(table["frame"]) == [0, 1, 2]
    assert np.isfinite(table[["p2p_rms_mm", "within_5mm", "seconds"]].to_numpy()).all()
    assert (table["seconds"] > table["sampler_seconds"]).all()
    for name in table["name"]:
        obj = read_obj(out / f"{name}.obj")
        np.testing.assert_array_equal(obj.faces, template.faces)
        np.testing.assert_array_equal(obj.face_uvs, template.face_wedges)
        np.testing.assert_allclose(obj.uvs, template.uvs, atol=1e-9)
        ply = trimesh.load(out / f"{name}.ply", process=False)
        np.testing.assert_allclose(ply.vertices, obj.vertices, atol=1e-3)
        # In the scan's coordinates: the capture moved the garment by ~(400, -100, 900) mm.
        assert np.linalg.norm(obj.vertices.mean(0) - [550.0, 50.0, 900.0]) < 150.0


def test_sequence_resumes(bundle_dir, scan_dir, tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    for name in ("scan_0.ply", "scan_1.ply"):
        shutil.copy(scan_dir / name, scans / name)
    out = tmp_path / "out"
    assert register_cli(bundle_dir, scans, out, "--keep-going") == 0
    first = {p.name: p.stat().st_mtime_ns for p in out.glob("scan_*")}
    before = pd.read_parquet(out / "frames.parquet")
    shutil.copy(scan_dir / "scan_2.ply", scans / "scan_2.ply")
    (out / "scan_1.obj").unlink()  # a frame killed before its meshes were both written
    assert register_cli(bundle_dir, scans, out, "--keep-going") == 0
    after = pd.read_parquet(out / "frames.parquet")
    assert list(after["name"]) == ["scan_0", "scan_1", "scan_2"]
    assert (out / "scan_0.ply").stat().st_mtime_ns == first["scan_0.ply"]
    assert (out / "scan_1.ply").stat().st_mtime_ns != first["scan_1.ply"]
    pd.testing.assert_frame_equal(after.iloc[:1], before.iloc[:1])


def test_a_run_failing_before_any_scan_leaves_no_partial_folder(bundle_dir, scan_dir,
                                                                 tmp_path, capsys):
    """A bad --coarse or --keypoints left ``.out.partial`` (the marker and resume key)."""
    trimesh.creation.box().export(tmp_path / "box.obj")  # not the template's topology
    (tmp_path / "keys.csv").write_text("vertex,x,y,z\n0,0,0,0\n")
    out = tmp_path / "out"
    assert register_cli(bundle_dir, scan_dir, out, "--coarse", str(tmp_path / "box.obj")) == 1
    assert register_cli(bundle_dir, scan_dir, out, "--keypoints",
                        str(tmp_path / "keys.csv")) == 1  # needs --coarse none
    assert len(error_lines(capsys)) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.obj", "keys.csv"]


def test_a_new_output_appears_whole_and_a_killed_run_resumes(bundle_dir, scan_dir, tmp_path,
                                                             monkeypatch):
    from clothreg.registration import user_scans

    real_save = user_scans.save_parquet
    saves = []

    def killed_at_the_last_table(*args, **kwargs):
        saves.append(args[0])
        if len(saves) == 2:  # the batch's table is written; the final one is not
            raise KeyboardInterrupt
        return real_save(*args, **kwargs)

    monkeypatch.setattr(user_scans, "save_parquet", killed_at_the_last_table)
    out = tmp_path / "out"
    partial = tmp_path / ".out.partial"
    assert register_cli(bundle_dir, scan_dir, out, "--keep-going") == 130
    monkeypatch.undo()
    # The output folder is absent (a workflow reruns the job); the finished scans wait in
    # the partial folder beside it.
    assert not out.exists()
    finished = set(pd.read_parquet(partial / "frames.parquet")["name"])
    assert finished
    done = {p.name: p.stat().st_mtime_ns for p in partial.glob("scan_*")
            if p.stem in finished}
    assert register_cli(bundle_dir, scan_dir, out, "--keep-going") == 0
    assert not partial.exists()
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("scan_*")
            if p.stem in finished} == done
    assert list(pd.read_parquet(out / "frames.parquet")["name"]) == ["scan_0", "scan_1",
                                                                   "scan_2"]
    # The folder keeps the key its scans were registered under (a rerun checks it).
    assert (out / user_scans.RESUME_FILE).is_file()


def test_a_finished_folder_of_other_settings_is_refused_not_mixed(bundle_dir, scan_dir,
                                                                  tmp_path, capsys):
    out = tmp_path / "out"
    assert register_cli(bundle_dir, scan_dir, out, "--keep-going") == 0
    meshes = {p.name: p.stat().st_mtime_ns for p in out.glob("scan_*")}
    table = pd.read_parquet(out / "frames.parquet")
    capsys.readouterr()
    assert register_cli(bundle_dir, scan_dir, out, "--keep-going", "--seed", "7") == 1
    (line,) = error_lines(capsys)
    assert str(out) in line and "another bundle, settings or options" in line
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("scan_*")} == meshes
    pd.testing.assert_frame_equal(pd.read_parquet(out / "frames.parquet"), table)
    # The same settings resume (nothing to do); --overwrite registers everything anew.
    assert register_cli(bundle_dir, scan_dir, out, "--keep-going") == 0
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("scan_*")} == meshes
    assert register_cli(bundle_dir, scan_dir, out, "--keep-going", "--seed", "7",
                        "--overwrite") == 0
    assert all(p.stat().st_mtime_ns != meshes[p.name] for p in out.glob("scan_*"))
    assert register_cli(bundle_dir, scan_dir, out, "--keep-going", "--seed", "7") == 0
    # A bundle exported again in place (other training, the same path) is another bundle.
    bundle = tmp_path / "garment.clothreg"
    shutil.copytree(bundle_dir, bundle)
    again = tmp_path / "again"
    assert register_cli(bundle, scan_dir, again, "--keep-going") == 0
    # ... and the same bundle copied elsewhere is the same one: the folder resumes.
    moved = tmp_path / "elsewhere" / "garment.clothreg"
    shutil.copytree(bundle, moved)
    registered = {p.name: p.stat().st_mtime_ns for p in again.glob("scan_*")}
    assert register_cli(moved, scan_dir, again, "--keep-going") == 0
    assert {p.name: p.stat().st_mtime_ns for p in again.glob("scan_*")} == registered
    meta = json.loads((bundle / "bundle.json").read_text())
    (bundle / "bundle.json").write_text(json.dumps({**meta, "fingerprint": "retrained"}))
    capsys.readouterr()
    assert register_cli(bundle, scan_dir, again, "--keep-going") == 1
    assert "another bundle" in error_lines(capsys)[0]


def test_a_row_of_another_file_of_the_same_name_is_not_reused(bundle_dir, scan_dir,
                                                              tmp_path):
    first, second = tmp_path / "first", tmp_path / "second"
    for folder, source in ((first, "scan_0.ply"), (second, "scan_1.ply")):
        folder.mkdir()
        shutil.copy(scan_dir / source, folder / "scan.ply")
    out = tmp_path / "out"
    assert register_cli(bundle_dir, first, out, "--keep-going") == 0
    before = (out / "scan.ply").stat().st_mtime_ns
    assert register_cli(bundle_dir, second, out, "--keep-going") == 0
    (row,) = pd.read_parquet(out / "frames.parquet").itertuples()
    assert Path(row.scan) == second / "scan.ply"
    assert (out / "scan.ply").stat().st_mtime_ns != before


def test_a_partial_folder_of_other_settings_is_not_resumed(bundle_dir, scan_dir, tmp_path,
                                                           monkeypatch):
    from clothreg.registration import user_scans

    real_write = user_scans.write_meshes

    def killed(*args, **kwargs):  # after its first scan: the partial folder is kept
        real_write(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(user_scans, "write_meshes", killed)
    out = tmp_path / "out"
    assert register_cli(bundle_dir, scan_dir, out, "--keep-going") == 130
    monkeypatch.undo()
    partial = tmp_path / ".out.partial"
    stale = partial / "scan_0.ply"
    stale.write_text("a mesh of another run")
    # The same table row as a finished scan, under another run's key: not to be trusted.
    pd.DataFrame({"name": ["scan_0"]}).to_parquet(partial / "frames.parquet")
    (partial / "scan_0.obj").write_text("a mesh of another run")
    (partial / user_scans.RESUME_FILE).write_text("another key\n")
    assert register_cli(bundle_dir, scan_dir, out, "--keep-going") == 0
    assert not partial.exists()
    assert trimesh.load(out / "scan_0.ply", process=False).vertices.shape[1] == 3
    assert list(pd.read_parquet(out / "frames.parquet")["name"]) == ["scan_0", "scan_1",
                                                                   "scan_2"]


def test_shard_gives_the_frames_of_the_whole_sequence(bundle_dir, scan_dir, tmp_path):
    assert register_cli(bundle_dir, scan_dir, tmp_path / "whole", "--keep-going") == 0
    assert register_cli(bundle_dir, scan_dir, tmp_path / "shard", "--keep-going",
                        "--shard", "1", "--frames-per-job", "2") == 0
    shard = pd.read_parquet(tmp_path / "shard/frames.parquet")
    assert list(shard["name"]) == ["scan_2"] and list(shard["frame"]) == [2]
    whole = trimesh.load(tmp_path / "whole/scan_2.ply", process=False).vertices
    part = trimesh.load(tmp_path / "shard/scan_2.ply", process=False).vertices
    np.testing.assert_allclose(part, whole, atol=1e-3)


@pytest.mark.parametrize("shard,words", [
    (["--shard", "2", "--frames-per-job", "2"], ["--shard 2", "past the end", "0-1 of 2"]),
    (["--shard", "1"], ["--shard 1", "needs --frames-per-job"]),
])
def test_a_shard_outside_the_sequence_is_refused(bundle_dir, scan_dir, tmp_path, capsys,
                                                 shard, words):
    # Three scans make shards 0 and 1 of two; shard 2 would write an empty folder, exit 0.
    assert register_cli(bundle_dir, scan_dir, tmp_path / "out", *shard) == 1
    errors = error_lines(capsys)
    assert len(errors) == 1 and all(word in errors[0] for word in words), errors
    assert not (tmp_path / "out").exists()


def test_a_mesh_scan_is_registered_and_a_folder_lists_only_point_clouds(
        bundle_dir, scan_dir, run_tree, tmp_path):
    from clothreg.errors import InputError
    from clothreg.registration.user_scans import scan_files

    _, template, truth = run_tree
    capture = tmp_path / "capture"
    shutil.copytree(scan_dir, capture)
    trimesh.Trimesh(truth[4] + [400.0, -100.0, 900.0], template.faces,
                    process=False).export(capture / "frame_4.obj")
    assert [p.name for p in scan_files([capture])] == ["scan_0.ply", "scan_1.ply",
                                                       "scan_2.ply"]
    assert scan_files([str(capture / "*.obj")]) == [capture / "frame_4.obj"]
    meshes_only = tmp_path / "meshes"
    meshes_only.mkdir()
    shutil.copy(capture / "frame_4.obj", meshes_only)
    with pytest.raises(InputError, match=r"no scan files .* name or glob them: --scan '.*\*\.obj'"):
        scan_files([meshes_only])
    assert register_cli(bundle_dir, capture / "frame_4.obj", tmp_path / "out",
                        "--keep-going") == 0
    row = pd.read_parquet(tmp_path / "out/frames.parquet").iloc[0]
    assert row["name"] == "frame_4" and np.isfinite(row["p2p_rms_mm"]), row["problem"]


def test_sphere_is_a_failed_fit(bundle_dir, scan_dir, tmp_path, capsys):
    scans = tmp_path / "scans"
    scans.mkdir()
    shutil.copy(scan_dir / "scan_0.ply", scans / "scan_0.ply")
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=150.0)
    center = np.array([550.0, 50.0, 900.0])
    points, normals = surface_scan(sphere.vertices + center, sphere.faces)
    write_cloud(scans / "sphere.ply", points, normals)
    assert register_cli(bundle_dir, scans, tmp_path / "out") == 1
    err = capsys.readouterr().err
    assert "sphere.ply: failed fit" in err
    (line,) = [line for line in err.splitlines() if ": error: " in line]
    assert "of 2 scans failed" in line and "--keep-going" in line
    table = pd.read_parquet(tmp_path / "out/frames.parquet").set_index("name")
    assert table.loc["sphere", "failed"]
    assert table.loc["sphere", "within_5mm"] < table.loc["scan_0", "within_5mm"]
    assert register_cli(bundle_dir, scans, tmp_path / "out", "--keep-going") == 0
    # another rule judges the stored fits again and registers nothing again
    registered = (tmp_path / "out/sphere.obj").stat().st_mtime_ns
    assert register_cli(bundle_dir, scans, tmp_path / "out", "--fit-rule",
                        '{"min_within": 0, "max_rms_mm": 1000}') == 0
    assert not pd.read_parquet(tmp_path / "out/frames.parquet")["failed"].any()
    assert (tmp_path / "out/sphere.obj").stat().st_mtime_ns == registered


def test_a_line_of_points_fails_alone(bundle_dir, scan_dir, tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    shutil.copy(scan_dir / "scan_0.ply", scans / "a.ply")
    write_cloud(scans / "b_line.ply", np.outer(np.linspace(0.0, 500.0, 400), [1.0, 0.5, 0.2]))
    assert register_cli(bundle_dir, scans, tmp_path / "out", "--keep-going") == 0
    table = pd.read_parquet(tmp_path / "out/frames.parquet").set_index("name")
    assert table.loc["b_line", "failed"] and "line" in table.loc["b_line", "problem"]
    assert (tmp_path / "out/a.obj").is_file() and not (tmp_path / "out/b_line.obj").exists()


def test_keypoints_guide_the_early_stage(bundle_dir, scan_dir, run_tree, tmp_path, capsys):
    _, template, _ = run_tree
    ids = np.arange(0, template.n_vertices, 7)
    table = pd.DataFrame({"vertex": ids, "x": template.vertices[ids, 0] + 400.0,
                          "y": template.vertices[ids, 1] - 100.0,
                          "z": template.vertices[ids, 2] + 900.0})
    table.to_csv(tmp_path / "kp.csv", index=False)
    scan = scan_dir / "scan_0.ply"
    assert register_cli(bundle_dir, scan, tmp_path / "a", "--keypoints",
                        str(tmp_path / "kp.csv")) == 1
    assert "--coarse none" in error_lines(capsys)[0]
    assert register_cli(bundle_dir, scan, tmp_path / "b", "--keypoints",
                        str(tmp_path / "kp.csv"), "--coarse", "none", "--keep-going") == 0
    table.assign(vertex=template.n_vertices).to_csv(tmp_path / "bad.csv", index=False)
    assert register_cli(bundle_dir, scan, tmp_path / "c", "--keypoints",
                        str(tmp_path / "bad.csv"), "--coarse", "none") == 1
    assert "bad.csv" in error_lines(capsys)[0]


def test_obj_keeps_the_real_tshirt_uv_wedges(real_tshirt, tmp_path):
    from clothreg.io.obj import read_obj
    from clothreg.registration.user_scans import write_meshes
    from clothreg.template import Template

    original = read_obj(real_tshirt / "template.obj")
    template = Template.from_obj(real_tshirt / "template.obj")
    moved = template.vertices + np.random.default_rng(0).normal(size=template.vertices.shape)
    write_meshes(tmp_path, "frame", moved, template)
    back = read_obj(tmp_path / "frame.obj")
    assert len(back.uvs) == len(original.uvs) == 10568
    np.testing.assert_allclose(back.uvs, original.uvs, atol=1e-9)
    np.testing.assert_array_equal(back.face_uvs, original.face_uvs)
    np.testing.assert_array_equal(back.faces, original.faces)
    np.testing.assert_allclose(back.vertices, moved, atol=1e-6)


@pytest.mark.parametrize("entry,words", [
    ({"hat1": "scans/"}, "user_scans: 'hat1' is not a garment"), ({"tshirt1": 3}, "user_scans")])
def test_config_user_scans_are_checked(entry, words):
    import yaml
    from conftest import REPO

    from clothreg.config import validate_config
    from clothreg.errors import ConfigError

    config = yaml.safe_load((REPO / "config/smoke.yaml").read_text())
    config["user_scans"] = entry
    with pytest.raises(ConfigError, match=words):
        validate_config(config)


def test_scan_files_are_a_sequence_in_natural_order(tmp_path, capsys):
    from clothreg.errors import InputError
    from clothreg.registration.user_scans import scan_files

    for name in ("f10.ply", "f2.ply", "f1.pcd", "notes.txt"):
        (tmp_path / name).write_text("")
    assert [p.name for p in scan_files([tmp_path])] == ["f1.pcd", "f2.ply", "f10.ply"]
    assert [p.name for p in scan_files([str(tmp_path / "f*.ply")])] == ["f2.ply", "f10.ply"]
    (tmp_path / "other").mkdir()
    (tmp_path / "other/f2.ply").write_text("")
    with pytest.raises(InputError, match="f2: two scans"):
        scan_files([tmp_path, tmp_path / "other"])
    with pytest.raises(InputError, match="no scan file matches"):
        scan_files([str(tmp_path / "g*.ply")])


def test_register_table_writes_the_reports_markdown(tmp_path):
    """The report shows frames.md (it cannot show the parquet table, a binary file), each
    failed fit flagged with its problem; the workflow builds it."""
    from test_workflow import snakemake

    from clothreg.registration.user_scans import TABLE_FILE

    shard = tmp_path / "shard_0"
    shard.mkdir()
    pd.DataFrame({"frame": [0, 1], "name": ["a", "b"], "scan": ["a.ply", "b.ply"],
                  "p2p_rms_mm": [0.5, 12.0], "within_5mm": [0.99, 0.4],
                  "extent_ratio": [1.0, 0.4], "failed": [False, True],
                  "problem": ["", "the scan is 0.40 times the mesh's size"],
                  "seconds": [1.0, 2.0], "coarse_seconds": [0.5, 0.5],
                  "sampler_seconds": [0.2, 0.2]}).to_parquet(shard / TABLE_FILE)
    assert main(["register-table", "--shards", str(shard), "--out", str(tmp_path / "t.parquet"),
                 "--out-md", str(tmp_path / "t.md")]) == 0
    text = (tmp_path / "t.md").read_text()
    assert "| a | 0.50 | 99% | 1.00 | ok |" in text
    assert "| b | 12.00 | 40% | 0.40 | **failed**: the scan is 0.40 times" in text
    assert "second" not in text  # a rerun gives the same file (frames.parquet times it)
    assert "2 scans, 1 failed fits." in text
    planned = snakemake("-n", "-p", "--nolock", "--forcerun", "user_scans_table",
                        "--configfile", "config/smoke.yaml")
    assert "--out-md results/smoke/user_scans/tshirt1/frames.md" in planned.stdout
