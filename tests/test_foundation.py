"""Foundation: template loader with wedges, ingestion errors, Procrustes, config, atomicity."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import trimesh
from conftest import deforming_sequence, grid_template, write_ingest_inputs
from scipy.spatial.transform import Rotation

from clothreg.atomic import atomic_dir, atomic_path
from clothreg.cli import main
from clothreg.config import load_config, validate_config
from clothreg.dataset import load_garment
from clothreg.errors import ConfigError
from clothreg.ingest import ingest
from clothreg.io.obj import write_obj
from clothreg.procrustes import apply_rigid, generalized_procrustes
from clothreg.template import Template

REPO = Path(__file__).resolve().parents[1]


# --- template with UV wedges -------------------------------------------------------------

def test_real_tshirt_keeps_every_wedge(real_tshirt, tmp_path):
    template = Template.from_obj(real_tshirt / "template.obj")
    assert (template.n_vertices, len(template.faces), template.n_wedges) == (10186, 20128, 10568)
    counts = template.wedges_per_vertex
    assert len(template.seam_vertices) == 373
    assert set(np.unique(counts[counts > 1])) <= {2, 3}
    # Every wedge belongs to the vertex its faces name.
    assert np.array_equal(template.wedge_vertex[template.face_wedges], template.faces)
    template.to_obj(tmp_path / "again.obj")
    again = Template.from_obj(tmp_path / "again.obj")
    assert again.n_wedges == 10568
    np.testing.assert_allclose(again.uvs, template.uvs, atol=1e-7)
    assert np.array_equal(again.face_wedges, template.face_wedges)


def test_ingest_real_tshirt_keeps_wedges(real_tshirt, tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for name in ("frame_4046.ply", "frame_skinned_004396.ply"):
        shutil.copy(real_tshirt / name, frames / name)
    ingest(frames, real_tshirt / "template.obj", tmp_path / "out", garment="tshirt")
    data = load_garment(tmp_path / "out")
    assert data.template.n_wedges == 10568
    assert data.vertices.shape == (2, 10186, 3) and data.vertices.dtype == np.float32
    assert list(data.frames["source"]) == ["frame_4046.ply", "frame_skinned_004396.ply"]
    assert data.meta["units"] == "mm" and data.meta["garment"] == "tshirt"


# --- ingestion: every error stops with a message and leaves nothing -----------------------

@pytest.fixture
def ingest_case(tmp_path):
    """A valid tiny input set; tests break one thing each."""
    return tmp_path, write_ingest_inputs(tmp_path)


def run_ingest(case_dir: Path, *extra: str, template: str = "template.obj") -> tuple[int, Path]:
    out = case_dir / "out"
    rc = main(["ingest", "--frames", str(case_dir / "frames"), "--template",
               str(case_dir / template), "--out", str(out), *extra])
    return rc, out


def assert_refused(rc: int, out: Path, capsys, *words: str) -> None:
    message = capsys.readouterr().err
    assert rc != 0
    for word in words:
        assert word in message, message
    assert not out.exists()
    assert not any(p.name.startswith(".out.") for p in out.parent.iterdir())


def test_ingest_vertex_count_mismatch(ingest_case, capsys):
    case, template = ingest_case
    trimesh.Trimesh(template.vertices[:-1], process=False).export(case / "frames" / "f001.ply")
    assert_refused(*run_ingest(case), capsys, "f001.ply", "vertices")


def test_ingest_face_list_mismatch(ingest_case, capsys):
    case, template = ingest_case
    trimesh.Trimesh(template.vertices, template.faces[::-1], process=False).export(
        case / "frames" / "f002.ply")
    assert_refused(*run_ingest(case), capsys, "f002.ply", "face list")


def test_ingest_nan_coordinates(ingest_case, capsys):
    case, template = ingest_case
    bad = template.vertices.copy()
    bad[5] = np.nan
    write_obj(case / "frames" / "f001.obj", bad, template.faces)
    (case / "frames" / "f001.ply").unlink()
    assert_refused(*run_ingest(case), capsys, "f001.obj", "NaN")


def test_ingest_inf_coordinates(ingest_case, capsys):
    case, template = ingest_case
    bad = template.vertices.copy()
    bad[7, 2] = np.inf
    write_obj(case / "frames" / "f000.obj", bad, template.faces)
    (case / "frames" / "f000.ply").unlink()
    assert_refused(*run_ingest(case), capsys, "f000.obj", "inf")


def test_ingest_template_without_uvs(ingest_case, capsys):
    case, template = ingest_case
    write_obj(case / "plain.obj", template.vertices, template.faces)
    assert_refused(*run_ingest(case, template="plain.obj"), capsys, "plain.obj", "UV")


def test_ingest_non_triangular_template(ingest_case, capsys):
    case, _ = ingest_case
    text = (case / "template.obj").read_text() + "f 1/1 2/2 3/3 4/4\n"
    (case / "quad.obj").write_text(text)
    assert_refused(*run_ingest(case, template="quad.obj"), capsys, "quad.obj", "triangles")


def test_ingest_non_triangular_frame(ingest_case, capsys):
    case, template = ingest_case
    write_obj(case / "frames" / "f001.obj", template.vertices, template.faces)
    (case / "frames" / "f001.ply").unlink()
    with open(case / "frames" / "f001.obj", "a") as fh:
        fh.write("f 1 2 3 4\n")
    assert_refused(*run_ingest(case), capsys, "f001.obj", "triangles")


def test_ingest_unreadable_file(ingest_case, capsys):
    case, _ = ingest_case
    (case / "frames" / "f001.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\n\x00\x13")
    assert_refused(*run_ingest(case), capsys, "f001.ply")


def test_ingest_empty_directory(ingest_case, capsys):
    case, _ = ingest_case
    for p in (case / "frames").iterdir():
        p.unlink()
    assert_refused(*run_ingest(case), capsys, "no .obj or .ply")


def test_ingest_suspicious_units(ingest_case, capsys):
    case, template = ingest_case
    in_metres = template.vertices / 1000.0
    write_obj(case / "template.obj", in_metres, template.faces, template.uvs,
              template.face_wedges)
    assert_refused(*run_ingest(case), capsys, "--units m")


def test_ingest_units_and_table(ingest_case, capsys):
    case, template = ingest_case
    write_obj(case / "template.obj", template.vertices / 1000.0, template.faces, template.uvs,
              template.face_wedges)
    for i, verts in enumerate(deforming_sequence(template, n_frames=3)):
        trimesh.Trimesh(verts / 1000.0, template.faces, process=False).export(
            case / "frames" / f"f{i:03d}.ply")
    pd.DataFrame({"source": ["f000.ply", "f001.ply", "f002.ply"], "clip": ["a", "a", "b"],
                  "subject": ["s0"] * 3}).to_csv(case / "table.csv", index=False)
    data = ingest(case / "frames", case / "template.obj", case / "out", table=case / "table.csv",
                  units="m")
    np.testing.assert_allclose(data.template.vertices, template.vertices, atol=1e-6)
    assert list(data.frames["clip"]) == ["a", "a", "b"]
    np.testing.assert_allclose(load_garment(case / "out").vertices,
                               deforming_sequence(template, 3), atol=1e-3)


# --- Procrustes --------------------------------------------------------------------------

def test_procrustes_recovers_random_rigid_motions():
    template = grid_template(12)
    canonical = deforming_sequence(template, n_frames=10, seed=3)
    rng = np.random.default_rng(7)
    rotations = Rotation.random(10, random_state=11).as_matrix()
    translations = rng.normal(scale=800.0, size=(10, 3))
    world = apply_rigid(canonical, rotations, translations)
    reference = generalized_procrustes(canonical, reference=template.vertices, tol=1e-9)
    result = generalized_procrustes(world, reference=template.vertices, tol=1e-9)
    # The normalised frames do not depend on the (unknown) rigid motion of each frame...
    assert np.abs(result.aligned - reference.aligned).max() < 1e-3
    # ...the stored transforms map them back to world coordinates...
    back = apply_rigid(result.aligned, result.rotations, result.translations)
    assert np.abs(back - world).max() < 1e-3
    # ...and for a rigidly moving shape they are exactly the applied motions.
    rigid = apply_rigid(np.broadcast_to(template.vertices, (10, *template.vertices.shape)),
                        rotations, translations)
    still = generalized_procrustes(rigid, reference=template.vertices, tol=1e-9)
    assert np.abs(still.aligned - template.vertices).max() < 1e-3
    np.testing.assert_allclose(still.rotations, rotations, atol=1e-9)
    np.testing.assert_allclose(still.translations, translations, atol=1e-6)


def test_procrustes_mean_is_stable():
    template = grid_template(10)
    frames = deforming_sequence(template, n_frames=8, seed=1)
    result = generalized_procrustes(frames, reference=template.vertices, tol=1e-10)
    np.testing.assert_allclose(result.aligned.mean(axis=0), result.mean, atol=1e-6)


# --- config ------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["config", "smoke", "full", "paper"])
def test_shipped_configs_validate(name):
    config = load_config(REPO / "config" / f"{name}.yaml")
    assert config["run"] == ("demo" if name == "config" else name)


def test_config_unknown_key_is_named():
    config = {"run": "x", "garments": {"a": {"source": "simulate"}}, "normalise": {}}
    with pytest.raises(ConfigError, match="normalise"):
        validate_config(config)


def test_config_wrong_type_is_named():
    config = {"run": "x", "garments": {"a": {"source": "simulate"}},
              "normalize": {"max_iter": "many"}}
    with pytest.raises(ConfigError, match="normalize/max_iter"):
        validate_config(config)


# --- atomic outputs ----------------------------------------------------------------------

def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.npy"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []


def test_atomic_dir_replaces_only_on_success(tmp_path):
    target = tmp_path / "garment"
    with atomic_dir(target) as tmp:
        (tmp / "a.txt").write_text("1")
    with pytest.raises(RuntimeError), atomic_dir(target) as tmp:
        (tmp / "a.txt").write_text("2")
        raise RuntimeError("killed")
    assert (target / "a.txt").read_text() == "1"
    assert [p.name for p in tmp_path.iterdir()] == ["garment"]


def test_atomic_outputs_get_the_permissions_of_a_plain_write(tmp_path):
    """mkstemp's private 0600 must not leak into results others on a cluster read."""
    import os
    import stat

    old = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "table.json") as tmp:
            tmp.write_text("{}")
        with atomic_dir(tmp_path / "model") as tmp:
            (tmp / "w.bin").write_bytes(b"0")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "table.json").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "model").stat().st_mode) == 0o755


def test_no_module_but_the_commands_imports_a_stage():
    # Stages (``<package>/stage.py``) do a command's file I/O; what two stages share lives
    # in a module both can import, so only the command layer may import a stage.
    import ast

    package = Path(__file__).resolve().parents[1] / "src/clothreg"
    offenders = []
    for path in package.rglob("*.py"):
        if "commands" in path.relative_to(package).parts:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([node.module or ""] if isinstance(node, ast.ImportFrom)
                     else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            offenders += [f"{path.relative_to(package)}: {name}" for name in names
                          if name.startswith("clothreg.") and name.endswith(".stage")]
    assert offenders == []


def test_every_command_is_described_and_takes_its_settings_as_json():
    """A subcommand's description is its run function's docstring; every --settings is
    one JSON block (commands/arguments.add_settings)."""
    import argparse

    from clothreg.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    with_settings = []
    for name, parser in sub.choices.items():
        assert parser.description, name
        for action in parser._actions:
            if "--settings" in action.option_strings:
                with_settings.append(name)
                assert action.metavar == "JSON" and "JSON" in action.help, name
    assert {"train-synorim", "scans", "bake-uv", "normalize", "splits"} <= set(with_settings)
