"""Issue 18: nothing of the user's is deleted, one line per expected failure, values are
checked as well as types, and ad-hoc MLflow stores land under the working directory."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import trimesh
import yaml
from conftest import REPO, deforming_sequence, grid_template, write_ingest_inputs

from clothreg import tracking
from clothreg.atomic import OUTPUT_MARKER, atomic_dir, check_output_dir
from clothreg.cli import main
from clothreg.config import Range, validate_config
from clothreg.dataset import load_garment
from clothreg.errors import ClothregWarning, ConfigError, InputError
from clothreg.io.obj import write_obj
from clothreg.prior.settings import PriorSettings
from clothreg.registration.settings import RegistrationSettings

DATASET_FILES = ("template.obj", "vertices.npy", "frames.parquet", "meta.json")


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> str:
    """One MLflow store for the module: creating a SQLite store takes seconds."""
    return f"sqlite:///{tmp_path_factory.mktemp('store') / 'mlflow.db'}"


@pytest.fixture
def case(tmp_path, monkeypatch, store):
    """A valid tiny ingest input (frames/, template.obj) in the working directory."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)
    return tmp_path, write_ingest_inputs(tmp_path)


def ingest_cli(root: Path, out: str | Path, *extra: str, frames: str = "frames") -> int:
    return main(["ingest", "--frames", str(root / frames), "--template",
                 str(root / "template.obj"), "--out", str(out), *extra])


def one_error_line(capsys, *words: str) -> str:
    """The command's stderr is one error line that holds every word, and no traceback."""
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if ": error: " in line]
    assert len(errors) == 1, err
    assert "Traceback" not in "\n".join(err)
    for word in words:
        assert word in errors[0], errors[0]
    return errors[0]


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


# --- 2. nothing of the user's is ever deleted ---------------------------------------------

def test_a_users_folder_survives_and_is_replaced_only_with_overwrite(case, capsys):
    root, _ = case
    mine = root / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("my thesis")
    assert ingest_cli(root, mine) == 1
    one_error_line(capsys, "mine", "not made by clothreg", "--overwrite")
    assert snapshot(mine) == {"notes.txt": b"my thesis"}
    assert ingest_cli(root, mine, "--overwrite") == 0
    assert not (mine / "notes.txt").exists() and (mine / OUTPUT_MARKER).is_file()


def test_a_folder_the_tool_made_is_replaced_on_a_rerun(case):
    root, _ = case
    assert ingest_cli(root, "out") == 0
    assert (root / "out" / OUTPUT_MARKER).is_file()
    assert ingest_cli(root, "out") == 0  # all of it the command's own
    # As Snakemake before a rerun: the declared outputs go, the marker (undeclared) stays.
    for name in DATASET_FILES[:2]:
        (root / "out" / name).unlink()
    assert ingest_cli(root, "out") == 0
    assert sorted(p.name for p in (root / "out").iterdir()) == sorted(
        [OUTPUT_MARKER, *DATASET_FILES])
    assert load_garment(root / "out").vertices.shape[0] == 3


def test_a_marked_folder_holding_a_users_file_is_kept(case, capsys):
    """``export-scans --out victim`` run again deleted the mynotes.txt added inside."""
    root, _ = case
    assert ingest_cli(root, "out") == 0
    (root / "out" / "mynotes.txt").write_text("mine")
    assert ingest_cli(root, "out") == 1
    one_error_line(capsys, "out: folder holds mynotes.txt, which clothreg ingest did not "
                   "write", "--overwrite to replace it")
    assert (root / "out" / "mynotes.txt").read_text() == "mine"
    assert ingest_cli(root, "out", "--overwrite") == 0
    assert not (root / "out" / "mynotes.txt").exists()


def test_a_folder_another_command_made_is_kept(tmp_path, capsys, monkeypatch):
    """``sample --out R/models/skirt1/synorim`` deleted the trained SyNoRiM model."""
    from clothreg.atomic import made_by, open_output_dir

    monkeypatch.chdir(tmp_path)
    with made_by("train-synorim"):
        open_output_dir("synorim")
    (tmp_path / "synorim" / "model.safetensors").write_text("weights")
    (tmp_path / "prior").mkdir()
    assert main(["sample", "--prior", "prior", "-n", "1", "--out", "synorim"]) == 1
    one_error_line(capsys, "synorim: folder was made by clothreg train-synorim, not "
                   "clothreg sample", "--overwrite to replace it")
    assert main(["bake-uv", "--data", "d", "--splits", "s", "--out", "synorim"]) == 1
    one_error_line(capsys, "made by clothreg train-synorim", "--overwrite to write into it")
    assert (tmp_path / "synorim" / "model.safetensors").read_text() == "weights"


@pytest.mark.parametrize("marker", ["", "Made by clothreg; a rerun replaces this folder "
                                        "and everything in it.\n",
                                    '{"command": "ingest", "files": 3}'])  # not a record
def test_an_old_marker_is_written_into_but_never_replaced(case, capsys, marker):
    """A marker of an earlier clothreg (or ``touch``) records neither command nor files:
    replacing the folder is refused while it holds anything but the marker."""
    from clothreg.atomic import check_output_dir

    root, _ = case
    (root / "old").mkdir()
    (root / "old" / OUTPUT_MARKER).write_text(marker)
    assert ingest_cli(root, "old") == 0  # only the marker: nothing is lost
    (root / "old" / OUTPUT_MARKER).write_text(marker)
    assert ingest_cli(root, "old") == 1
    one_error_line(capsys, "old: folder was made by an earlier clothreg", "--overwrite")
    assert snapshot(root / "old")["meta.json"]
    assert check_output_dir(root / "old", replaced=False) == root / "old"


def test_an_empty_folder_is_used(case):
    """An empty --out is filled, not replaced: its permissions stay the user's."""
    root, _ = case
    (root / "empty").mkdir()
    os.chmod(root / "empty", 0o750)
    inode = (root / "empty").stat().st_ino
    assert ingest_cli(root, "empty") == 0
    assert (root / "empty").stat().st_ino == inode
    assert (root / "empty").stat().st_mode & 0o7777 == 0o750
    assert sorted(p.name for p in (root / "empty").iterdir()) == sorted(
        [OUTPUT_MARKER, *DATASET_FILES])
    assert [p.name for p in root.iterdir() if p.name.startswith(".")] == []


@pytest.mark.parametrize("out,words", [
    ("frames", "the output --out is the input --frames"),  # the issue's `--out caps`
    ("frames/sub", "inside the input"),
    (".", "would replace the input"),  # the issue's `--out .`: the frames lie in it
    ("template.obj", "the output --out is the input --template"),
])
def test_an_input_is_never_an_output(case, capsys, out, words):
    root, _ = case
    before = snapshot(root)
    assert ingest_cli(root, out, "--overwrite") == 1
    one_error_line(capsys, words)
    assert snapshot(root) == before


def test_the_working_directory_is_never_replaced(case, capsys, monkeypatch):
    root, _ = case
    work = root / "elsewhere"
    work.mkdir()
    (work / "keep.txt").write_text("1")
    monkeypatch.chdir(work)
    assert ingest_cli(root, ".", "--overwrite") == 1
    one_error_line(capsys, "working directory")
    assert (work / "keep.txt").read_text() == "1"


@pytest.mark.parametrize("out", ["scans/g", "splits", "uv/g", "models/g/synorim/x"])
def test_export_model_never_replaces_what_it_reads(tmp_path, capsys, out):
    """``export-model --out R/scans/skirt1`` deleted the training scans it fingerprints."""
    from clothreg.bundle import run_inputs

    for path in run_inputs(tmp_path, "g").values():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.mkdir() if not path.suffix else path.write_text("the run's")
        (path.parent / OUTPUT_MARKER).write_text("")
    before = snapshot(tmp_path)
    assert main(["export-model", "--run", str(tmp_path), "--garment", "g", "--settings", "{}",
                 "--out", str(tmp_path / out)]) == 1
    one_error_line(capsys, "the output folder")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("flags,words", [
    (["--settings", '{"prior": "nonexist"}'], ["models/g/nonexist: no such prior folder"]),
    (["--settings", '{"coarse": "bogus"}'], ["variant.coarse: 'bogus'", "synorim"]),
    (["--config", str(REPO / "config/full.yaml"), "--variant", "ours_x0"],
     ["models/g/prior_x0: no such prior folder", "'prior_x0'"]),
])
def test_export_model_refuses_a_prior_or_coarse_method_it_cannot_package(tmp_path, capsys,
                                                                         flags, words):
    """``--variant ours_x0`` wrote a bundle saying prior_x0 that held models/<g>/prior."""
    (tmp_path / "run/models/g/prior").mkdir(parents=True)
    assert main(["export-model", "--run", str(tmp_path / "run"), "--garment", "g", *flags,
                 "--out", str(tmp_path / "g.clothreg")]) == 1
    one_error_line(capsys, *words)
    assert not (tmp_path / "g.clothreg").exists()


def test_normalize_refuses_its_input_as_output(case, capsys):
    root, _ = case
    assert ingest_cli(root, "data") == 0
    before = snapshot(root / "data")
    assert main(["normalize", "--data", "data", "--out", "data"]) == 1
    one_error_line(capsys, "the output --out is the input --data")
    assert snapshot(root / "data") == before


def test_atomic_dir_marks_its_folders_and_refuses_unmarked_ones(tmp_path):
    with atomic_dir(tmp_path / "made") as tmp:
        (tmp / "a").write_text("1")
    assert (tmp_path / "made" / OUTPUT_MARKER).is_file()
    (tmp_path / "user").mkdir()
    (tmp_path / "user" / "b").write_text("2")
    with pytest.raises(InputError, match="not made by clothreg"), \
            atomic_dir(tmp_path / "user") as tmp:
        pytest.fail("the body must not run")
    assert (tmp_path / "user" / "b").read_text() == "2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["made", "user"]  # no temporaries


def test_unrecorded_files_are_what_clothreg_did_not_write(tmp_path):
    """What the workflow checks before Snakemake deletes a folder output whole: files its
    marker does not list (Snakemake's own timestamp aside); a folder without a marker is all
    the user's; one filled file by file cannot be told, so nothing."""
    from clothreg.atomic import SNAKEMAKE_STAMP, open_output_dir, unrecorded_files

    with atomic_dir(tmp_path / "made") as tmp:
        (tmp / "a").write_text("1")
    (tmp_path / "made" / SNAKEMAKE_STAMP).touch()
    assert unrecorded_files(tmp_path / "made") == []
    (tmp_path / "made" / "notes.txt").write_text("mine")
    assert unrecorded_files(tmp_path / "made") == ["notes.txt"]
    (tmp_path / "user").mkdir()
    (tmp_path / "user" / "b").write_text("2")
    assert unrecorded_files(tmp_path / "user") == ["b"]
    (open_output_dir(tmp_path / "filled") / "notes.txt").write_text("mine")
    assert unrecorded_files(tmp_path / "filled") == []


@pytest.mark.parametrize("command,out", [
    (["ingest", "--frames", "frames", "--template", "template.obj"], "locked/out"),
    (["bake-uv", "--data", "d", "--splits", "s"], "locked/uv"),  # made file by file
    (["bake-uv", "--data", "d", "--splits", "s"], "locked"),  # written into
    (["list-scans", "--scan", "frames"], "locked/list.txt"),
])
def test_an_unwritable_output_is_refused_before_any_work(case, capsys, monkeypatch, command,
                                                         out):
    """It failed after the work, naming a hidden temporary (``.ig.sh9pr_n4.tmp``). The
    folder is locked by os.access: a chmod would not stop root, as CI may be."""
    root, _ = case
    locked = root / "locked"
    locked.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: (
        Path(path).resolve() != locked and real_access(path, mode)))
    assert main([*command, "--out", out]) == 1
    one_error_line(capsys, f"{out}: cannot write in {locked} (permission denied)")
    assert list(locked.iterdir()) == []


def test_check_output_dir_refuses_a_symlink(tmp_path):
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "real")
    with pytest.raises(InputError, match="symbolic link"):
        check_output_dir(tmp_path / "link", overwrite=True)


# --- 3. one error boundary in the CLI ------------------------------------------------------

BAD_REGISTRATION_SETTINGS = [
    ("{tau: 2", "not valid JSON"),
    ("[1, 2]", "must be a JSON object"),
    ('{"tau": "2"}', "expected an integer"),
    ('{"device": "tpu"}', "tpu"),
    ('{"rho": NaN}', "finite"),
    ('{"tua": 3}', "unknown keys"),
]


@pytest.mark.parametrize("settings,words", BAD_REGISTRATION_SETTINGS)
def test_register_settings_are_one_line_errors(tmp_path, capsys, settings, words):
    rc = main(["register", "--prior", str(tmp_path / "prior"), "--scan", str(tmp_path / "s.ply"),
               "--out", str(tmp_path / "r.ply"), "--settings", settings])
    assert rc == 1
    one_error_line(capsys, "--settings", words)


@pytest.mark.parametrize("rule,words", [
    ('{"min_within": 2}', "--fit-rule: fit_rule.min_within: 2 must be <= 1"),
    ('{"extent_ratio": [1.5, 2]}', "fit_rule.extent_ratio: [1.5, 2]; expected [low, high]"),
    ('{"within_mm": 10}', "fit_rule: unknown keys ['within_mm']"),
])
def test_a_bad_fit_rule_is_one_line_before_any_work(tmp_path, capsys, rule, words):
    assert main(["register", "--model", str(tmp_path / "none"), "--scan", "s.ply", "--out",
                 str(tmp_path / "out"), "--fit-rule", rule]) == 1
    one_error_line(capsys, words)
    assert not (tmp_path / "out").exists()


def test_the_fit_rule_of_a_noisy_scanner_still_fails_the_wrong_scans():
    """docs/registration.md: min_within 0.5 passes good fits to 5-mm-noisy scans (0.60-0.68
    within 5 mm, RMS 5.1-6.8 mm); the wrong scans measured there still fail."""
    from clothreg.registration.residuals import FitThresholds, fit_problem

    noisy = FitThresholds.from_dict({"min_within": 0.5})
    wrong = {"sphere": (0.66, 9.1, 0.98), "plane": (0.64, 40.6, 0.95),
             "thin cylinder": (0.82, 22.2, 0.74), "x2": (0.15, 86.0, 1.26),
             "x0.5": (0.76, 4.1, 0.57), "cm": (1.0, 0.7, 0.11)}
    for name, (within, rms, extent) in wrong.items():
        residuals = {"within_5mm": within, "p2p_rms_mm": rms, "extent_ratio": extent}
        assert fit_problem(residuals, noisy) is not None, name
    for within, rms in ((0.68, 5.11), (0.60, 6.76)):
        residuals = {"within_5mm": within, "p2p_rms_mm": rms, "extent_ratio": 1.0}
        assert fit_problem(residuals, noisy) is None
        assert fit_problem(residuals, FitThresholds()) is not None


def test_register_checks_its_output_type_before_any_work(tmp_path, capsys):
    # Neither the prior nor the scan exists: the output is checked first.
    rc = main(["register", "--prior", str(tmp_path / "prior"), "--scan", str(tmp_path / "s.ply"),
               "--out", str(tmp_path / "r.txt")])
    assert rc == 1
    one_error_line(capsys, "r.txt", ".ply or .obj")
    (tmp_path / "folder.ply").mkdir()
    assert main(["register", "--prior", "p", "--scan", "s.ply", "--out",
                 str(tmp_path / "folder.ply")]) == 1
    one_error_line(capsys, "is a folder")


def test_register_refuses_to_overwrite_its_scan(tmp_path, capsys):
    (tmp_path / "s.ply").write_text("mine")
    assert main(["register", "--prior", "p", "--scan", str(tmp_path / "s.ply"), "--out",
                 str(tmp_path / "s.ply")]) == 1
    one_error_line(capsys, "the output --out is the input --scan")
    assert (tmp_path / "s.ply").read_text() == "mine"


def test_register_keeps_an_existing_file_without_overwrite(tmp_path, capsys):
    (tmp_path / "r.ply").write_text("mine")
    assert main(["register", "--prior", "p", "--scan", "s.ply", "--out",
                 str(tmp_path / "r.ply")]) == 1
    one_error_line(capsys, "r.ply", "exists", "--overwrite")
    assert (tmp_path / "r.ply").read_text() == "mine"


@pytest.mark.parametrize("command", [
    ["sample", "--prior", "p", "--out", "o"],
    ["train-prior", "--layout", "l.safetensors", "--maps", "m.npy", "--out", "o"],
])
def test_a_device_that_torch_cannot_name_is_one_line(tmp_path, capsys, command):
    assert main([*command, "--device", "tpu"]) == 1
    one_error_line(capsys, "'tpu'", "cuda:N")


def test_train_prior_refuses_a_string_for_an_integer(tmp_path, capsys):
    rc = main(["train-prior", "--layout", "l.safetensors", "--maps", "m.npy", "--out",
               str(tmp_path / "p"), "--settings", '{"steps": "5"}'])
    assert rc == 1
    one_error_line(capsys, "prior.steps", "expected an integer", "'5'")


def test_a_duplicated_row_of_the_ingest_table(case, capsys):
    root, _ = case
    pd.DataFrame({"source": ["f000.ply", "f001.ply", "f001.ply", "f002.ply"],
                  "clip": ["a", "a", "b", "b"]}).to_csv(root / "table.csv", index=False)
    assert ingest_cli(root, "out", "--table", str(root / "table.csv")) == 1
    one_error_line(capsys, "table.csv", "2 rows for frame file f001.ply")
    assert not (root / "out").exists()


@pytest.mark.parametrize("name,content,words", [
    ("meta.json", b"{not json", "meta.json"),
    ("meta.json", b"[1, 2]", "JSON object"),
    ("vertices.npy", b"\x93NUMPY garbage", "vertices.npy"),
    ("vertices.npy", b"1 2 3\n", "vertices.npy: cannot read vertices (not an .npy array"),
    ("frames.parquet", b"PAR1 truncated", "frames.parquet"),
])
def test_a_corrupt_dataset_file_is_named(case, capsys, name, content, words):
    root, _ = case
    assert ingest_cli(root, "data") == 0
    (root / "data" / name).write_bytes(content)
    assert main(["normalize", "--data", "data", "--out", "norm"]) == 1
    one_error_line(capsys, words)
    assert not (root / "norm").exists()


@pytest.mark.parametrize("kind", ["text", "npy"])
def test_a_file_named_npz_that_is_no_archive_is_one_line(tmp_path, capsys, kind):
    """numpy takes a text file for a pickle, and reads an .npy as one array, which has no
    members (a TypeError traceback): both are one line."""
    scans = tmp_path / "scans.npz"
    if kind == "text":
        scans.write_text("frame,x,y,z\n0,1,2,3\n")
    else:
        with open(scans, "wb") as fh:
            np.save(fh, np.zeros((2, 3)))
    assert main(["export-scans", "--scans", str(scans), "--normalized",
                 str(tmp_path / "normalized"), "--out", str(tmp_path / "out")]) == 1
    line = one_error_line(capsys, "scans.npz", "not an .npz archive")
    assert "pickle" not in line


@pytest.mark.parametrize("command,words", [
    (["aggregate", "--tables", "{folder}", "--out-dir", "{out}"],
     ["{folder}: a folder, not a metrics table"]),
    (["figures", "--frames-table", "{folder}", "--error-plot", "{out}/e.png"],
     ["{folder}: a folder, not a frames table"]),
    (["figures", "--frames-table", "{other}", "--error-plot", "{out}/e.png"],
     ["other.parquet: frames table lacks columns ['method', 'garment'"]),
    (["floors-table", "--floors", "{text}", "--summary", "{other}", "--out-md", "{out}/f.md",
      "--out-png", "{out}/f.png"], ["text.parquet: cannot read floors table"]),
    (["tune-summary", "--registration", "{sweep}", "--coarse", "{binary}", "--garments", "g",
      "--out-md", "{out}/t.md", "--out-png", "{out}/t.png"],
     ["binary.csv: cannot read coarse sweep table"]),
])
def test_a_table_that_is_no_such_table_is_one_line(tmp_path, capsys, command, words):
    """pandas reads a folder as an empty partitioned table, and a stage's own tables were
    read without a check: a KeyError or pyarrow/pandas traceback, now one line."""
    paths = {"folder": tmp_path / "tables", "out": tmp_path / "out",
             "other": tmp_path / "other.parquet", "text": tmp_path / "text.parquet",
             "sweep": tmp_path / "sweep.parquet", "binary": tmp_path / "binary.csv"}
    paths["folder"].mkdir()
    pd.DataFrame({"x": [1]}).to_parquet(paths["other"])
    paths["text"].write_text("garment,split\n")
    pd.DataFrame({"setting": ["rho"], "value": ["1"], "split": ["validation_interp"],
                  "E_v": [1.0], "E_pt": [1.0], "E_ps": [1.0]}).to_parquet(paths["sweep"])
    with open(paths["binary"], "wb") as fh:
        np.save(fh, np.zeros(3))
    names = {k: str(v) for k, v in paths.items()}
    assert main([part.format(**names) for part in command]) == 1
    one_error_line(capsys, *(word.format(**names) for word in words))
    assert not paths["out"].exists()


@pytest.mark.parametrize("frames,nan,words", [
    ([0, 5], False, "frame 5 is not a frame of the normalised dataset (0-2)"),
    ([-1, 1], False, "frame -1 is not a frame"),  # was the last frame's transform
    ([0, 1], True, "the scan of frame 1 has NaN or inf points"),
])
def test_export_scans_refuses_frames_outside_the_dataset_and_nan_points(
        tmp_path, capsys, frames, nan, words):
    from clothreg.scans import ScanSet, save_scans

    normalized = tmp_path / "normalized"
    normalized.mkdir()
    np.save(normalized / "rotations.npy", np.tile(np.eye(3), (3, 1, 1)))
    np.save(normalized / "translations.npy", np.zeros((3, 3)))
    points = np.ones((2, 50, 3), dtype=np.float32)
    points[1, 7] = np.nan if nan else 1.0
    save_scans(tmp_path / "scans.npz", ScanSet(np.array(frames), points, points))
    assert main(["export-scans", "--scans", str(tmp_path / "scans.npz"), "--normalized",
                 str(normalized), "--out", str(tmp_path / "out")]) == 1
    one_error_line(capsys, "scans.npz", words)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("suffix", [".npy", ".ply"])
def test_nan_coarse_targets_are_refused_when_read(tiny_prior, tmp_path, capsys, suffix):
    prior, template = tiny_prior
    targets = template.vertices.copy()
    targets[3] = np.nan
    path = tmp_path / f"targets{suffix}"
    if suffix == ".npy":
        np.save(path, targets)
    else:
        trimesh.Trimesh(targets, template.faces, process=False).export(path)
    (tmp_path / "scan.ply").write_text("not read: the targets are checked first")
    assert main(["register", "--prior", str(prior), "--scan", str(tmp_path / "scan.ply"),
                 "--out", str(tmp_path / "out.ply"), "--targets", str(path),
                 "--settings", '{"device": "cpu"}']) == 1
    one_error_line(capsys, path.name, "coarse targets have NaN or inf")
    assert not (tmp_path / "out.ply").exists()


def test_a_truncated_binary_ply_scan_is_refused_before_any_work(tiny_prior, tmp_path, capsys):
    import open3d as o3d

    from clothreg.registration.inputs import check_ply_complete

    prior, template = tiny_prior
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        deforming_sequence(template, n_frames=1)[0]))
    o3d.io.write_point_cloud(str(tmp_path / "whole.ply"), cloud)
    check_ply_complete(tmp_path / "whole.ply")
    data = (tmp_path / "whole.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: int(len(data) * 0.9)])  # Open3D fills zeros
    assert main(["register", "--prior", str(prior), "--scan", str(tmp_path / "cut.ply"),
                 "--out", str(tmp_path / "out.ply"), "--settings", '{"device": "cpu"}']) == 1
    one_error_line(capsys, "cut.ply", "truncated or corrupt PLY file")
    assert not (tmp_path / "out.ply").exists()


@pytest.mark.parametrize("name,words", [("text.ply", "not a PLY file"),
                                        ("text.pcd", "not a valid PCD file")])
def test_a_scan_that_is_no_point_cloud_is_one_line(tiny_prior, tmp_path, capfd, name, words):
    """Not Open3D's own (coloured) warning, nor its PLY reader's, before clothreg's line."""
    prior, _ = tiny_prior
    (tmp_path / name).write_text("x y z\n")
    assert main(["register", "--prior", str(prior), "--scan", str(tmp_path / name),
                 "--out", str(tmp_path / "out.ply"), "--settings", '{"device": "cpu"}']) == 1
    out, err = capfd.readouterr()
    assert "Open3D" not in out + err and "RPly" not in out + err
    (line,) = [line for line in err.splitlines() if ": error: " in line]
    assert name in line and words in line


def test_register_prior_flags_a_failed_fit_as_register_model_does(tiny_prior, tmp_path,
                                                                  capsys):
    import open3d as o3d

    prior, template = tiny_prior
    mesh = trimesh.Trimesh(deforming_sequence(template, n_frames=1)[0], template.faces)
    points, _ = trimesh.sample.sample_surface(mesh, 400, seed=0)
    o3d.io.write_point_cloud(str(tmp_path / "scan.ply"), o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(points * 0.5)))  # half the garment's size
    command = ["register", "--prior", str(prior), "--scan", str(tmp_path / "scan.ply"),
               "--out", str(tmp_path / "out.ply"), "--no-progress", "--settings",
               '{"device": "cpu", "sample_steps": 2, "tau": 0, "final_repeats": 0}']
    assert main(command) == 1
    one_error_line(capsys, "scan.ply: failed fit", "--keep-going exits 0")
    assert (tmp_path / "out.ply").is_file()  # kept, as register --model keeps its meshes
    assert main([*command, "--overwrite", "--keep-going"]) == 0
    assert "scan.ply: failed fit" in capsys.readouterr().err


def _tiny_layout(path: Path) -> None:
    from clothreg.uv.layout import UVLayout

    UVLayout.from_template(grid_template(), 16, refine="none").save(path)


def test_a_truncated_safetensors_file_is_named(tmp_path, capsys):
    _tiny_layout(tmp_path / "layout.safetensors")
    data = (tmp_path / "layout.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 2])
    np.save(tmp_path / "maps.npy", np.zeros((2, 3, 16, 16), dtype=np.float32))
    assert main(["train-prior", "--layout", str(tmp_path / "cut.safetensors"), "--maps",
                 str(tmp_path / "maps.npy"), "--out", str(tmp_path / "p")]) == 1
    one_error_line(capsys, "cut.safetensors", "UV layout")


def test_truncated_prior_weights_are_named(tmp_path, capsys):
    from clothreg.io.model_folder import WEIGHTS_FILE
    from clothreg.prior.model import LAYOUT_FILE, build_unet, save_prior

    prior = tmp_path / "prior"
    settings = PriorSettings(block_out_channels=(8, 16), norm_num_groups=4)
    _tiny_layout(prior / LAYOUT_FILE)
    save_prior(prior, build_unet(settings, 16), settings, 16, fingerprint="untrained")
    (prior / WEIGHTS_FILE).write_bytes(b"\x40\x00\x00\x00\x00\x00\x00\x00{")  # cut short
    assert main(["sample", "--prior", str(prior), "--out", str(tmp_path / "s"),
                 "--device", "cpu"]) == 1
    one_error_line(capsys, WEIGHTS_FILE, "prior weights")


def test_a_corrupt_mlflow_store_is_named(case, capsys, monkeypatch):
    root, _ = case
    store = root / "store.db"
    store.write_bytes(b"SQLite format 3\x00" + b"\xff" * 600)  # a header, then garbage
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{store}")
    assert ingest_cli(root, "out") == 1
    one_error_line(capsys, "store.db", "MLflow store")
    store.write_bytes(b"this is a text file")
    assert ingest_cli(root, "out") == 1
    one_error_line(capsys, "store.db", "not an SQLite database")


def test_a_file_system_error_is_one_line(monkeypatch, capsys):
    import clothreg.commands.data as data

    def denied(args):
        raise PermissionError(13, "Permission denied", "/data/capture")

    monkeypatch.setattr(data, "run_normalize", denied)
    assert main(["normalize", "--data", "d", "--out", "o"]) == 1
    assert one_error_line(capsys).endswith("error: /data/capture: Permission denied")


def test_debug_shows_the_traceback():
    with pytest.raises(ConfigError, match="expected an integer"):
        main(["--debug", "register", "--prior", "p", "--scan", "s.ply", "--out", "r.ply",
              "--settings", '{"tau": "2"}'])
    with pytest.raises(ConfigError):
        main(["register", "--prior", "p", "--scan", "s.ply", "--out", "r.ply",
              "--settings", "[]", "--debug"])


def test_the_command_line_prints_one_line_and_exits_1(tmp_path):
    """Through a real process: exactly one line on stderr, and a traceback with --debug."""
    command = [sys.executable, "-m", "clothreg", "register", "--prior", "p", "--scan", "s.ply",
               "--out", "r.ply", "--settings", '{"tau": "2"}']
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    plain = subprocess.run(command, capture_output=True, text=True, env=env, cwd=tmp_path)
    assert plain.returncode == 1
    assert plain.stderr.splitlines() == [
        "clothreg register: error: --settings: variant.tau: expected an integer, got '2' (str)"]
    debug = subprocess.run([*command, "--debug"], capture_output=True, text=True, env=env,
                           cwd=tmp_path)
    assert debug.returncode == 1 and "Traceback" in debug.stderr


@pytest.mark.parametrize("command,words", [
    (["register", "--model", "b", "--scan", "s.ply", "--out", "o", "--threads", "-3"],
     ["argument --threads", "-3 must be >= 1"]),
    (["register", "--model", "b", "--scan", "s.ply", "--out", "o", "--shard", "-1"],
     ["argument --shard", "-1 must be >= 0"]),
    (["register", "--model", "b", "--scan", "s.ply", "--out", "o", "--frames-per-job", "x"],
     ["argument --frames-per-job", "'x' is not an integer"]),
    (["sample", "--prior", "p", "--out", "o", "--steps", "0"], ["--steps", "0 must be >= 1"]),
    (["sample", "--prior", "p", "--out", "o", "--eta", "nan"], ["--eta", "not a finite"]),
    (["sample", "--prior", "p", "--out", "o", "--eta", "5"], ["--eta", "5 must be <= 1"]),
    (["train-prior", "--layout", "l", "--maps", "m", "--out", "o", "--seed", "-1"],
     ["--seed", "must be >= 0"]),
    (["compare", "a", "b", "--rtol", "-0.1"], ["--rtol", "must be >= 0"]),
    (["no-such-command"], ["invalid choice"]),
])
def test_a_bad_option_value_is_a_usage_error_with_exit_1(capsys, command, words):
    """Refused while parsing, before any file is read (``--threads -3`` was a traceback
    from torch.set_num_threads); exit 1 like every expected failure, not argparse's 2;
    one line, without argparse's usage block above it."""
    with pytest.raises(SystemExit) as stopped:
        main(command)
    assert stopped.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    prog = "clothreg" if command[0] == "no-such-command" else f"clothreg {command[0]}"
    assert err[0].startswith(f"{prog}: error: ") and err[0].endswith(f"(see {prog} --help)")
    for word in words:
        assert word in err[0], err[0]


def test_a_missing_argument_is_one_line_through_a_real_process(tmp_path):
    """The usage block argparse prints above its error made a refusal several lines."""
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    done = subprocess.run([sys.executable, "-m", "clothreg", "register", "--model", "b", "--scan",
                           "s.ply"],
                          capture_output=True, text=True, env=env, cwd=tmp_path)
    assert done.returncode == 1
    assert done.stderr.splitlines() == [
        "clothreg register: error: the following arguments are required: --out "
        "(see clothreg register --help)"]


@pytest.mark.parametrize("command,source", [
    (["infer-coarse", "--method", "mean", "--normalized", "n", "--scans", "{f}", "--out", "{f}"],
     "--scans"),
    (["noise", "--scans", "{f}", "--out", "{f}", "--kind", "gaussian", "--level", "2"],
     "--scans"),
    (["run-baseline", "--method", "lap_reg", "--normalized", "n", "--scans", "s.npz",
      "--coarse", "{f}", "--out", "{f}"], "--coarse"),
    (["evaluate", "--method", "ours", "--garment", "g", "--results", "{f}", "--normalized", "n",
      "--splits", "s", "--scans", "s", "--out", "{f}"], "--results"),
    (["sample", "--prior", "{d}", "--out", "{d}/"], "--prior"),
])
def test_an_output_naming_an_input_is_refused_before_any_work(tmp_path, capsys, monkeypatch,
                                                               command, source):
    """``infer-coarse --scans s.npz --out s.npz`` replaced the user's scans with its output."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.npz").write_text("my scans")
    (tmp_path / "prior").mkdir()
    argv = [a.format(f="mine.npz", d="prior") for a in command]
    assert main(argv) == 1
    one_error_line(capsys, "the output --out is the input", source)
    assert (tmp_path / "mine.npz").read_text() == "my scans"
    assert list((tmp_path / "prior").iterdir()) == []


# A stage command filling a folder file by file, with the output files it writes there.
FOLDER_FILLERS = [
    (["bake-uv", "--data", "d", "--splits", "s", "--out", "{o}"], "stats.json"),
    (["train-prior", "--layout", "l", "--maps", "m", "--out", "{o}"], "config.json"),
    (["prior-quality", "--prior", "p", "--maps", "m", "--template", "t", "--out", "{o}"],
     "quality.json"),
    (["train-synorim", "--normalized", "n", "--splits", "s", "--scans", "x", "--out", "{o}"],
     "config.json"),
    (["train-baseline", "--method", "pca", "--normalized", "n", "--splits", "s", "--out", "{o}"],
     "config.json"),
    (["sim-quality", "--data", "d", "--out", "{o}"], "summary.json"),
    (["scans", "--data", "d", "--splits", "s", "--out-dir", "{o}"], "quality.parquet"),
]


@pytest.mark.parametrize("command,written", FOLDER_FILLERS)
def test_a_stage_never_writes_into_a_users_folder(tmp_path, capsys, monkeypatch, command,
                                                  written):
    """``bake-uv --out ~/notes`` replaced the user's stats.json and mask.png there."""
    monkeypatch.chdir(tmp_path)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / written).write_text("the user's")
    assert main([a.format(o="mine") for a in command]) == 1
    one_error_line(capsys, "mine: folder exists, is not empty and was not made by clothreg",
                   "--overwrite to write into it")
    assert snapshot(mine) == {written: b"the user's"}


def test_aggregate_never_overwrites_a_table_in_its_shared_folder(tmp_path, capsys):
    (tmp_path / "summary.md").write_text("my summary")
    assert main(["aggregate", "--tables", "t.parquet", "--out-dir", str(tmp_path)]) == 1
    one_error_line(capsys, "summary.md: exists", "--overwrite")
    assert (tmp_path / "summary.md").read_text() == "my summary"


@pytest.mark.parametrize("command,written", FOLDER_FILLERS[:1] + FOLDER_FILLERS[-1:])
def test_a_stage_that_fails_before_writing_leaves_no_folder(tmp_path, capsys, monkeypatch,
                                                            command, written):
    monkeypatch.chdir(tmp_path)
    assert main([a.format(o="new/out") for a in command]) == 1
    assert "not made by clothreg" not in capsys.readouterr().err
    assert not (tmp_path / "new").exists()
    (tmp_path / "ours").mkdir()
    (tmp_path / "ours" / OUTPUT_MARKER).write_text("")
    (tmp_path / "ours" / written).write_text("an earlier run's")
    assert main([a.format(o="ours") for a in command]) == 1  # a rerun may write into it
    assert "not made by clothreg" not in capsys.readouterr().err
    assert (tmp_path / "ours" / written).is_file()


def test_a_claimed_folder_may_lie_in_an_input_but_never_hold_one(tmp_path, capsys, monkeypatch):
    """prior-quality writes into the prior's folder; bake-uv must not fill its data's."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "prior").mkdir()
    assert main(["prior-quality", "--prior", "prior", "--maps", "m", "--template", "t",
                 "--out", "prior/quality"]) == 1
    assert "--out" not in one_error_line(capsys)  # it got as far as reading the prior
    assert list((tmp_path / "prior").iterdir()) == []
    (tmp_path / "ours" / "data").mkdir(parents=True)
    (tmp_path / "ours" / OUTPUT_MARKER).write_text("")
    assert main(["bake-uv", "--data", "ours/data", "--splits", "s", "--out", "ours"]) == 1
    one_error_line(capsys, "ours: the output folder holds the input ours/data")


def test_overwrite_writes_into_a_users_folder_without_claiming_it(tmp_path):
    """A marked folder may later be replaced whole (``sample --out``): the user's files in
    a folder written into with --overwrite must not make it one."""
    import argparse

    from clothreg.commands.arguments import claimed_output_folder

    (tmp_path / "keep.txt").write_text("mine")
    args = argparse.Namespace(fills_folder="out", out=str(tmp_path), overwrite=True)
    with claimed_output_folder(args):
        (tmp_path / "stats.json").write_text("{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt", "stats.json"]
    new = argparse.Namespace(fills_folder="out", out=str(tmp_path / "new"), overwrite=False)
    with claimed_output_folder(new):
        (tmp_path / "new" / "stats.json").write_text("{}")
    assert (tmp_path / "new" / OUTPUT_MARKER).is_file()


@pytest.mark.parametrize("command,name", [
    (["evaluate", "--method", "ours", "--garment", "g", "--results", "r.npz", "--normalized",
      "n", "--splits", "s", "--scans", "s", "--out", "{f}"], "m.parquet"),
    (["noise", "--scans", "s.npz", "--out", "{f}", "--kind", "gaussian", "--level", "2"],
     "noisy.npz"),
    (["splits-table", "--splits", "s.parquet", "--garments", "g", "--out", "{f}"], "sets.md"),
    (["compare", "a", "b", "--csv", "{f}"], "table.csv"),
    (["register-shard", "--prior", "p", "--scans", "s", "--splits", "s", "--normalized", "n",
      "--shard", "0", "--frames-per-job", "1", "--meshes", "m", "--out", "{f}"], "shard.npz"),
])
def test_an_existing_output_file_is_kept_without_overwrite(tmp_path, capsys, monkeypatch,
                                                           command, name):
    """Whether clothreg wrote a file cannot be told: an existing one is the user's."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / name).write_text("the user's")
    assert main([a.format(f=name) for a in command]) == 1
    one_error_line(capsys, f"{name}: exists; give a new file name, or --overwrite")
    assert (tmp_path / name).read_text() == "the user's"


def test_overwrite_replaces_an_output_file_and_a_wrong_type_is_refused(tmp_path, capsys,
                                                                       monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "scans").mkdir()
    (tmp_path / "scans" / "a.ply").write_text("")
    (tmp_path / "list.txt").write_text("the user's")
    assert main(["list-scans", "--scan", "scans", "--out", "list.txt", "--overwrite"]) == 0
    assert (tmp_path / "list.txt").read_text() == "scans/a.ply\n"
    assert main(["infer-coarse", "--method", "mean", "--normalized", "n", "--scans", "s",
                 "--out", "coarse.txt"]) == 1
    one_error_line(capsys, "coarse.txt: the output must be a .npz file")
    os.mkfifo(tmp_path / "pipe.txt")  # renamed onto, a device or pipe would be replaced
    assert main(["list-scans", "--scan", "scans", "--out", "pipe.txt", "--overwrite"]) == 1
    one_error_line(capsys, "pipe.txt: is not a regular file")


@pytest.mark.parametrize("scan,out,words", [
    ("scans", "scans/frame_000000.ply", "would overwrite the input scans/frame_000000.ply"),
    ("scans/*.ply", "scans/frame_000000.ply", "would overwrite the input"),
    ("scans", "scans/list.txt", "lies inside the input scans"),
])
def test_list_scans_never_writes_over_a_scan_it_found(tmp_path, capsys, monkeypatch, scan,
                                                      out, words):
    """The guard compared the paths given: a scan found in a folder or glob was written
    over, even though an input is never an output (--overwrite or not)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "scans").mkdir()
    (tmp_path / "scans" / "frame_000000.ply").write_text("a scan")
    before = snapshot(tmp_path)
    assert main(["list-scans", "--scan", scan, "--out", out, "--overwrite"]) == 1
    one_error_line(capsys, out, words)
    assert snapshot(tmp_path) == before


def test_a_register_shard_never_writes_into_a_folder_of_another_shards_scans(
        tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / f"{folder}0.ply").write_text("a scan")
    before = snapshot(tmp_path)
    assert main(["register", "--model", "bundle", "--scan", "a/*.ply", "b/*.ply", "--shard", "0",
                 "--frames-per-job", "1", "--out", "b", "--overwrite"]) == 1
    one_error_line(capsys, "b: the output folder would replace the input b")
    assert snapshot(tmp_path) == before


# Output folders a command checks itself (written whole, or polymorphic: register --out).
SELF_CHECKED_FOLDERS = {("ingest", "out"), ("normalize", "out"), ("simulate", "out"),
                        ("sample", "out"), ("export-model", "out"), ("export-scans", "out"),
                        ("register", "out"), ("register-shard", "meshes"),
                        ("aggregate", "out_dir")}


def test_every_output_argument_is_checked_and_can_be_overwritten():
    """A new command's output gets the checks by being declared (add_output_file or
    fills_folder); an undeclared one fails here."""
    import argparse

    from clothreg.cli import build_parser
    from clothreg.commands.arguments import OUTPUT_ARGUMENTS

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, command in sub.choices.items():
        declared = {dest for dest, _ in command.get_default("output_files") or ()}
        declared.add(command.get_default("fills_folder"))
        outputs = {a.dest for a in command._actions if a.dest in OUTPUT_ARGUMENTS}
        for dest in outputs:
            assert dest in declared or (name, dest) in SELF_CHECKED_FOLDERS, (name, dest)
        if outputs:
            assert command.get_default("overwrite") is False, name


STAGE_KILLED_MID_WRITE = """
import sys, time
import clothreg.commands.data as data
from clothreg.atomic import atomic_path
from clothreg.cli import main

def writing(args):
    with atomic_path(args.out + "/vertices.npy") as tmp:
        tmp.write_bytes(b"half a file")
        print("writing", flush=True)
        time.sleep(60)

data.run_normalize = writing
sys.exit(main(["normalize", "--data", "d", "--out", sys.argv[1]]))
"""


def start_killed_mid_write(out: Path) -> subprocess.Popen:
    """A command writing ``out/vertices.npy``, stopped half-way (its temporary there)."""
    out.mkdir()
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    proc = subprocess.Popen([sys.executable, "-c", STAGE_KILLED_MID_WRITE, str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, cwd=out.parent)
    assert proc.stdout.readline().strip() == "writing"
    return proc


def test_sigterm_ends_a_command_through_its_cleanup(tmp_path):
    """Snakemake, scancel and SLURM's time limit send SIGTERM: the command stops like
    Ctrl-C, with one line and exit 143, and leaves no temporary file."""
    out = tmp_path / "out"
    proc = start_killed_mid_write(out)
    assert [p.name for p in out.iterdir()]  # the temporary file is there
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 143
    assert stderr.splitlines() == ["clothreg normalize: terminated"]
    assert list(out.iterdir()) == []


def test_the_temporaries_a_sigkill_left_go_with_the_next_write_and_nothing_else(tmp_path):
    """SIGKILL (the OOM killer, SLURM past its grace time) skips every ``finally``: its
    hidden temporaries stayed for ever. The next write of the same output removes those
    of its writers that are gone on this host; a live writer's, another output's, another
    host's, an older clothreg's, a link and what it points to are left alone."""
    from clothreg.atomic import HOST, save_text

    out = tmp_path / "out"
    proc = start_killed_mid_write(out)
    proc.kill()
    proc.communicate(timeout=60)
    (left,) = out.glob(".vertices.*")
    assert left.name.startswith(f".vertices.{proc.pid}-{HOST}.") and left.suffix == ".npy"
    gone, live = proc.pid, os.getpid()
    users = tmp_path / "users"
    users.mkdir()
    (users / "notes.txt").write_text("mine")
    kept = [f".vertices.{live}-{HOST}.abcd1234.tmp.npy", ".vertices.abcd1234.tmp.npy",
            f".vertices.{gone}-otherhost.abcd1234.tmp.npy", f".other.{gone}-{HOST}.ab12.tmp.npy",
            f".vertices.{gone}-{HOST}.abcd1234.tmp.npy.bak",
            f".vertices.5.{gone}-{HOST}.abcd1234.tmp.npy"]  # of vertices.5.npy
    for name in kept:
        (out / name).write_text("x")
    folder_entry, link = (f".vertices.{gone}-{HOST}.{r}.tmp.npy" for r in ("folder12", "link1"))
    (out / folder_entry).mkdir()  # not the kind written
    (out / link).symlink_to(users / "notes.txt")
    kept += [folder_entry, link]
    save_text(out / "vertices.npy", "done")
    assert not left.exists() and (out / "vertices.npy").read_text() == "done"
    assert sorted(kept) == sorted(p.name for p in out.glob(".*") if p.name != OUTPUT_MARKER)

    folder = tmp_path / "folder"
    stale = [f".folder.{gone}-{HOST}.abcd1234.tmp", f".folder.{gone}-{HOST}.abcd1234.old"]
    others = [f".folder.{live}-{HOST}.abcd1234.tmp", f".folder.{gone}-{HOST}.abcd1234.tmp2"]
    for name in stale + others:
        (tmp_path / name).mkdir()
        (tmp_path / name / "a.npy").write_text("x")
    (tmp_path / f".folder.{gone}-{HOST}.link1234.tmp").symlink_to(users)
    with atomic_dir(folder) as new:
        (new / "a.txt").write_text("a")
    assert (folder / "a.txt").read_text() == "a"
    assert not any((tmp_path / name).exists() for name in stale)
    assert all((tmp_path / name / "a.npy").is_file() for name in others)
    assert (users / "notes.txt").read_text() == "mine"


# --- 4. values are checked, not only types ---------------------------------------------------

@pytest.mark.parametrize("values,words", [
    ({"sample_steps": 0}, "sample_steps"),
    ({"tau": -1}, "tau"),
    ({"tau": 51}, "sample_steps=50"),
    ({"tau": 999}, "tau=999"),
    ({"rho": 0.0}, "rho"),
    ({"rho": -1.0}, "rho"),
    ({"max_step_rms": 0}, "max_step_rms"),
    ({"huber_p2p_mm": 0}, "huber_p2p_mm"),
    ({"batch_frames": 0}, "batch_frames"),
    ({"max_points": 10}, "max_points"),
    ({"device": "tpu"}, "tpu"),
    ({"device": "cuda:x"}, "cuda:x"),
    ({"tau": 2.0}, "expected an integer"),
    ({"rho": float("inf")}, "finite"),
    ({"rho": True}, "expected a number"),
    ({"precision": "fp16"}, "precision"),
])
def test_registration_settings_refuse_bad_values(values, words):
    with pytest.raises(ConfigError, match=words.replace("(", r"\(")):
        RegistrationSettings.from_dict(values)


@pytest.mark.parametrize("device", ["auto", "cpu", "cuda", "cuda:1", "mps"])
def test_registration_settings_accept_every_device(device):
    assert RegistrationSettings.from_dict({"device": device}).device == device


@pytest.mark.parametrize("values,words", [
    ({"steps": 0}, "prior.steps"),
    ({"steps": "5"}, "expected an integer"),
    ({"lr": 0.0}, "prior.lr"),
    ({"beta_start": 0.03}, "beta_start"),
    ({"ema_decay": 1.0}, "ema_decay"),
    ({"device": "tpu"}, "tpu"),
    ({"block_out_channels": [16, 0]}, "block_out_channels"),
])
def test_prior_settings_refuse_bad_values(values, words):
    with pytest.raises(ConfigError, match=words):
        PriorSettings.from_dict(values)


def _schema() -> dict:
    return yaml.safe_load((REPO / "workflow" / "schemas" / "config.schema.yaml").read_text())


def test_schema_and_settings_name_the_same_precisions():
    from clothreg.config import PRECISIONS

    variant = _schema()["$defs"]["registration_variant"]["properties"]
    assert variant["precision"]["enum"] == list(PRECISIONS)
    for precision in PRECISIONS:
        assert RegistrationSettings.from_dict({"precision": precision}).precision == precision


def test_range_describes_the_violation():
    assert Range(minimum=1).problem(0) == "must be >= 1"
    assert Range(exclusive_minimum=0).problem(0) == "must be > 0"
    assert Range(minimum=0, maximum=1).problem(0.5) is None


def _smoke_config() -> dict:
    return yaml.safe_load((REPO / "config" / "smoke.yaml").read_text())


@pytest.mark.parametrize("change,words", [
    (lambda c: c["registration"]["variants"].update(ours={"tau": 999}), "tau=999"),
    (lambda c: c["splits"].update(offset=c["splits"]["stride"]), "splits/offset"),
    (lambda c: c["registration"]["defaults"].update(rho=0), "rho"),
    (lambda c: c["registration"]["defaults"].update(device="tpu"), "device"),
    (lambda c: c["prior"].update(device="tpu"), "device"),
    (lambda c: c["prior"].update(beta_end=1.5), "beta_end"),
    (lambda c: c.setdefault("normalize", {}).update(max_iter=0), "max_iter"),
    # a swept value is checked as its tune candidate (the floor variant with that value)
    (lambda c: c["tune"].update(registration={"rho": [0.1, -1]}), r"tune/registration\.rho"),
    (lambda c: c["tune"].update(registration={"tau": [30]}), "tau=30 must lie in"),
    # the smoke T-shirt is simulated in arm_raise and torso_twist (and its two rare clips)
    (lambda c: c["splits"].update(extrapolation_clips=["walk"]),
     "'walk' is not simulated for tshirt1"),
    (lambda c: c["splits"].update(validation_clips=["arms_diagonal_overhead"]),
     "'arms_diagonal_overhead' is not simulated for skirt1"),
    (lambda c: c["splits"].update(extrapolation_clips=["torso_twist"],
                                  validation_clips=["torso_twist"]),
     "'torso_twist' is also an extrapolation clip"),
    (lambda c: c["simulation"].update(extrapolation_clip={"tshirt": "arms_diagonal_overhead"}),
     "validation clip must differ"),
    (lambda c: c["simulation"].update(fps=1000.0), "fps × dt must be <= 1"),
    (lambda c: c["simulation"].update(subjects=["subject_00", "subject_00"]), "non-unique"),
    # the tune job samples the garment's prior: its steps bound the candidates'
    (lambda c: c["tune"].update(registration={"sample_steps": [5000]}), "train_timesteps"),
    (lambda c: c["tune"].update(registration={"prior": ["prior"]}), "selects an input"),
    # the smoke prior halves the 32-pixel maps twice (3 U-Net levels), the VAE 4 times
    (lambda c: c["uv"].update(resolution=30), "prior: UV resolution 30 is not divisible by 4"),
    (lambda c: c["prior"].update(patch_size=3), "not divisible by 12"),
    (lambda c: c.setdefault("baselines", {}).setdefault("vae", {}).update(
        channels=[8, 8, 8, 8, 8, 8]), "baselines/vae: UV resolution 32 is not divisible"),
    (lambda c: c.setdefault("baselines", {}).setdefault("vae", {}).update(groups=3),
     "groups=3"),
    (lambda c: c["scans"]["rig"].update(side_cameras=0, top_cameras=0), "at least 1"),
    (lambda c: c["scans"].update(points=10_000_000), "twice the rig"),
    (lambda c: c["scans"]["noise"].update(gaussian=[2.0, 2.0000001]), "two levels"),
    (lambda c: c["scans"]["noise"].update(gaussian=[]),
     "experiments/noise: names methods, but scans/noise"),
    (lambda c: c["garments"]["skirt1"].update(template="t.obj"),
     "garments/skirt1/pattern: only T-shirt templates"),
    (lambda c: c["garments"]["skirt1"].update(units="cm"), "garments/skirt1/units: only for"),
    (lambda c: c["garments"]["skirt1"].update(frames=""), "garments/skirt1/frames"),
    (lambda c: c["scans"].update(up_axis_by_garment={"tshirt_1": "z"}),
     "scans/up_axis_by_garment: 'tshirt_1' is not a garment"),
])
def test_a_bad_config_value_is_refused_before_any_job(change, words):
    config = _smoke_config()
    change(config)
    with pytest.raises(ConfigError, match=words):
        validate_config(config)


def test_the_shipped_configs_pass_the_value_checks():
    for name in ("config", "smoke", "full", "paper"):
        validate_config(yaml.safe_load((REPO / "config" / f"{name}.yaml").read_text()))


@pytest.mark.parametrize("settings,words", [
    ('{"resolutoin": 800}', "resolutoin"),
    ('{"fps": "fast"}', "simulation.fps: expected a number"),
    ('{"frames_per_clip": 1}', "frames_per_clip"),
])
def test_simulate_settings_refuse_unknown_keys_and_bad_values(tmp_path, capsys, settings,
                                                             words):
    rc = main(["simulate", "--garment", "g", "--pattern", "tshirt1", "--settings", settings,
               "--out", str(tmp_path / "g")])
    assert rc == 1
    one_error_line(capsys, words)
    assert not (tmp_path / "g").exists()


def test_ingest_refuses_a_template_with_a_nan_vertex(case, capsys):
    root, template = case
    bad = template.vertices.copy()
    bad[4, 1] = np.nan
    write_obj(root / "template.obj", bad, template.faces, template.uvs, template.face_wedges)
    assert ingest_cli(root, "out") == 1
    one_error_line(capsys, "template.obj", "NaN")


def test_ingest_refuses_absurd_coordinates(case, capsys):
    root, template = case
    huge = deforming_sequence(template, n_frames=1)[0] * 1e30
    trimesh.Trimesh(huge, template.faces, process=False).export(root / "frames" / "f001.ply")
    assert ingest_cli(root, "out") == 1
    one_error_line(capsys, "f001.ply", "10 km")
    assert not (root / "out").exists()


def test_ingest_warns_about_duplicated_frames_and_strict_refuses_them(case, capsys):
    root, _ = case
    (root / "frames" / "f003.ply").write_bytes((root / "frames" / "f001.ply").read_bytes())
    assert ingest_cli(root, "out") == 0
    err = capsys.readouterr().err
    assert "clothreg ingest: warning:" in err and "f003.ply" in err and "f001.ply" in err
    assert ingest_cli(root, "strict", "--strict") == 1
    one_error_line(capsys, "f003.ply", "duplicated frame")
    assert not (root / "strict").exists()


def test_ingest_warning_is_a_clothreg_warning(case):
    from clothreg.ingest import ingest

    root, _ = case
    (root / "frames" / "f003.ply").write_bytes((root / "frames" / "f000.ply").read_bytes())
    with pytest.warns(ClothregWarning, match="f003.ply"):
        ingest(root / "frames", root / "template.obj", root / "out")


def test_ingest_refuses_the_template_lying_in_the_frames_folder(case, capsys):
    root, template = case
    write_obj(root / "frames" / "template.obj", template.vertices, template.faces,
              template.uvs, template.face_wedges)
    assert main(["ingest", "--frames", "frames", "--template", "frames/template.obj",
                 "--out", "out"]) == 1
    one_error_line(capsys, "template.obj", "the template, not a frame", "--pattern")
    assert main(["ingest", "--frames", "frames", "--template", "frames/template.obj",
                 "--pattern", "f*.ply", "--out", "out"]) == 0
    assert load_garment(root / "out").vertices.shape[0] == 3


def test_ingest_names_a_stray_mesh_and_suggests_pattern(case, capsys):
    root, _ = case
    trimesh.creation.box().export(root / "frames" / "scan_raw.ply")
    assert ingest_cli(root, "out") == 1
    one_error_line(capsys, "scan_raw.ply", "--pattern")


def test_ingest_refuses_units_that_make_a_garment_larger_than_any(case, capsys):
    root, _ = case
    assert ingest_cli(root, "out", "--units", "m") == 1  # the frames are in mm
    one_error_line(capsys, "template.obj", "more than any garment", "--units")
    assert not (root / "out").exists()


def test_ingest_refuses_a_pattern_outside_its_folder_and_a_garment_name_with_a_slash(
        case, capsys):
    root, template = case
    trimesh.Trimesh(template.vertices, template.faces, process=False).export(root / "stray.ply")
    assert ingest_cli(root, "out", "--pattern", "../*") == 1
    one_error_line(capsys, "stray.ply", "reaches outside the frames directory")
    assert ingest_cli(root, "out", "--garment", "a/b") == 1
    one_error_line(capsys, "--garment 'a/b'")
    assert not (root / "out").exists()


def test_ingest_names_the_first_face_that_differs(case, capsys):
    root, template = case
    faces = template.faces.copy()
    faces[2] = faces[2][::-1]
    trimesh.Trimesh(deforming_sequence(template, n_frames=1)[0], faces,
                    process=False).export(root / "frames" / "f001.ply")
    assert ingest_cli(root, "out") == 1
    one_error_line(capsys, "f001.ply", f"face 2 is {faces[2].tolist()}")


def test_normalize_refuses_one_folder_as_frames_and_capture_and_names_a_bad_dataset(
        case, capsys):
    root, _ = case
    assert ingest_cli(root, "data") == 0
    assert main(["normalize", "--data", "data", "--capture", "data", "--out", "norm"]) == 1
    one_error_line(capsys, "given as both --data and --capture")
    vertices = np.load(root / "data" / "vertices.npy")
    vertices[0, 0, 0] = np.nan
    np.save(root / "data" / "vertices.npy", vertices)
    assert main(["normalize", "--data", "data", "--out", "norm"]) == 1
    one_error_line(capsys, f"{Path('data')}: dataset: vertices contain NaN")
    assert not (root / "norm").exists()


def test_a_config_that_is_not_yaml_and_a_missing_split_table_are_one_line(tmp_path, capsys):
    from clothreg.config import load_config
    from clothreg.splits import load_splits

    (tmp_path / "bad.yaml").write_text("prior: [1, 2\nsteps: 3\n")
    with pytest.raises(ConfigError) as error:
        load_config(tmp_path / "bad.yaml")
    assert "\n" not in str(error.value) and "not valid YAML (line 2" in str(error.value)
    with pytest.raises(InputError, match="absent.parquet: cannot read split table "
                                         r"\(no such file\)"):
        load_splits(tmp_path / "absent.parquet")


@pytest.mark.parametrize("flags,words", [
    (["--settings", '{"max_iter": 0}'], "normalize.max_iter: 0 must be >= 1"),
    (["--settings", '{"max_iter": 2.5}'], "expected an integer"),
    (["--settings", '{"tol_mm": NaN}'], "nan is not a finite number"),
    (["--settings", '{"tol_mm": 0}'], "normalize.tol_mm: 0 must be > 0"),
    (["--settings", '{"tol": 1}'], "unknown keys"),
])
def test_normalize_refuses_iterations_and_tolerances_that_cannot_align(case, capsys, flags,
                                                                      words):
    root, _ = case
    assert ingest_cli(root, "data") == 0
    assert main(["normalize", "--data", "data", "--out", "norm", *flags]) == 1
    one_error_line(capsys, words)
    assert not (root / "norm").exists()


@pytest.mark.parametrize("content,words", [
    (b"", "no MLflow store"), (b"not a database at all", "not an SQLite database")])
def test_compare_refuses_a_file_that_is_not_a_store(tmp_path, capsys, content, words):
    db = tmp_path / "mlflow.db"
    db.write_bytes(content)
    assert main(["compare", "demo", "smoke", "--tracking-uri", f"sqlite:///{db}"]) == 1
    one_error_line(capsys, str(db), words)
    assert db.read_bytes() == content  # not turned into a store


def test_compare_refuses_a_table_it_cannot_write(tmp_path, capsys):
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
    assert main(["compare", "--outputs", str(tmp_path / "a"), str(tmp_path / "b"),
                 "--csv", str(tmp_path / "t.csv")]) == 1
    one_error_line(capsys, "--csv", "--outputs")
    assert not (tmp_path / "t.csv").exists()


# --- 5. MLflow for ad-hoc commands -----------------------------------------------------------

def test_adhoc_store_is_under_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv(tracking.RESULTS_ENV, raising=False)
    monkeypatch.delenv(tracking.RUN_ENV, raising=False)
    monkeypatch.chdir(tmp_path)
    uri = tracking.tracking_uri()
    assert uri == f"sqlite:///{tmp_path.resolve() / 'results' / 'adhoc' / 'mlflow.db'}"
    assert not uri.removeprefix("sqlite:///").startswith(str(tracking.REPO_ROOT))
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "file:///elsewhere")
    assert tracking.tracking_uri() == "file:///elsewhere"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "mine.db")  # a plain path: an SQLite file
    assert tracking.tracking_uri() == f"sqlite:///{tmp_path.resolve() / 'mine.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "databricks")  # MLflow's name, not a path
    assert tracking.tracking_uri() == "databricks"
    assert not (tmp_path / "mine.db").exists()


@pytest.mark.parametrize("uri,words", [
    ("bogus://x", "not an MLflow store URI"),
    ("{root}", "a folder, not an MLflow store"),
    ("sqlite:///{root}/notes.txt", "not an SQLite database"),
    ("sqlite:///{root}/notes.txt/mlflow.db", "notes.txt is a file, so the store cannot be made"),
])
def test_a_bad_tracking_uri_is_refused_before_any_work(case, capsys, monkeypatch, uri, words):
    """Only ``compare`` checked it: a stage did its work (register-shard its whole shard; a
    spooled run the whole workflow) and then failed in MLflow or logged nowhere useful."""
    from clothreg.tracking_spool import SPOOL_ENV

    root, _ = case
    (root / "notes.txt").write_text("my notes")
    uri = uri.format(root=root)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv(SPOOL_ENV, str(root / "spool"))
    assert ingest_cli(root, "out") == 1
    one_error_line(capsys, f"MLFLOW_TRACKING_URI {uri}: ", words)
    assert not (root / "out").exists() and not (root / "spool").exists()
    assert (root / "notes.txt").read_text() == "my notes"


def test_the_configs_tracking_uri_gets_the_same_check(tmp_path):
    """The workflow exports it as every job's MLFLOW_TRACKING_URI: refused at the config
    check (``snakemake -n``), naming the key, not by every job."""
    (tmp_path / "notes.txt").write_text("my notes")
    config = {"run": "x", "garments": {"g": {"source": "simulate", "pattern": "skirt1"}}}
    for uri, words in [("bogus://x", "not an MLflow store URI"),
                       (f"sqlite:///{tmp_path / 'notes.txt'}", "not an SQLite database")]:
        with pytest.raises(ConfigError, match=f"^mlflow.tracking_uri {uri}: {words}"):
            validate_config({**config, "mlflow": {"tracking_uri": uri}})
    new = f"sqlite:///{tmp_path / 'new' / 'mlflow.db'}"  # its folder is made when it logs
    assert validate_config({**config, "mlflow": {"tracking_uri": new}})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_a_relative_sqlite_path_meant_absolute_is_refused(tmp_path, monkeypatch):
    """sqlite:///tmp/x/mlflow.db is tmp/x/mlflow.db below the working folder (the absolute
    form has four slashes): its first folder missing there but one of / is refused, before
    a new store is made under ./tmp/; ./ or that folder present here is a relative path."""
    monkeypatch.chdir(tmp_path)
    uri = "sqlite:///tmp/x/mlflow.db"
    with pytest.raises(InputError, match=r"^MLFLOW_TRACKING_URI sqlite:///tmp/x/mlflow.db: "
                       r"names tmp/x/mlflow.db below .* write sqlite:////tmp/x/mlflow.db "
                       r"\(four slashes\)"):
        tracking.store_uri(uri, "MLFLOW_TRACKING_URI")
    assert not list(tmp_path.iterdir())
    meant = "sqlite:///./tmp/x/mlflow.db"
    assert tracking.store_uri(meant, "MLFLOW_TRACKING_URI") == meant
    (tmp_path / "tmp").mkdir()
    assert tracking.store_uri(uri, "MLFLOW_TRACKING_URI") == uri
    assert tracking.store_uri("sqlite:///mlflow.db", "MLFLOW_TRACKING_URI")  # no folder


def test_compare_looks_for_stores_under_the_working_directory_only(tmp_path, monkeypatch):
    from clothreg.compare.runs import default_uri

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert default_uri("demo", cwd=tmp_path) == \
        f"sqlite:///{tmp_path.resolve() / 'results' / 'demo' / 'mlflow.db'}"


def test_an_adhoc_command_logs_to_the_working_directory(case, monkeypatch):
    root, _ = case
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    monkeypatch.delenv(tracking.RESULTS_ENV, raising=False)
    monkeypatch.delenv(tracking.RUN_ENV, raising=False)
    assert ingest_cli(root, "out") == 0
    assert (root / "results" / "adhoc" / "mlflow.db").is_file()
