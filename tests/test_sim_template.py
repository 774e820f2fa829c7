"""`source: simulate` with a user's `template`: the mesh as given, the mannequin fitted in."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from clothreg.config import validate_config
from clothreg.dataset import load_garment
from clothreg.errors import ConfigError, InputError
from clothreg.io.obj import write_obj
from clothreg.sim.fitting import CLEARANCE, SNAG_SHARE, fit_mannequin
from clothreg.sim.mannequin import envelope_subject, get_subject, signed_distance
from clothreg.sim.patterns import make_pattern, sew
from clothreg.sim.quality import write_quality
from clothreg.sim.settings import SimulationSettings
from clothreg.sim.simulate import simulate, write_simulation
from clothreg.sim.user_template import load_user_template, tshirt_openings
from clothreg.template import Template

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "patterned_tshirt" / "template.obj"
TINY = SimulationSettings.from_dict({"subjects": ["subject_00"], "clips": ["arm_raise"],
                                    "frames_per_clip": 6, "fps": 5.0, "settle_s": 0.4})
# Capture coordinates: the garment turned and moved away from the mannequin's axes.
TURN = Rotation.from_euler("xyz", [100.0, -30.0, 60.0], degrees=True).as_matrix()
SHIFT = np.array([-140.0, -300.0, 2650.0])


@pytest.fixture(scope="module")
def user_template(tmp_path_factory) -> Path:
    garment = sew(make_pattern("tshirt1", envelope_subject()), 300)
    vertices = garment.vertices * 1000.0 @ TURN.T + SHIFT  # as a capture gives it: mm
    path = tmp_path_factory.mktemp("user") / "shirt.obj"
    write_obj(path, vertices, garment.faces, garment.uvs, garment.face_uvs)
    return path


@pytest.fixture(scope="module")
def simulated(user_template):
    return simulate("user_shirt", "tshirt1", TINY, 0, progress=False,
                    template=str(user_template))


def _write_variant(path: Path, template: Template, vertices=None, faces=None,
                   uvs: bool = True) -> Path:
    vertices = template.vertices if vertices is None else vertices
    faces = template.faces if faces is None else faces
    wedges = template.face_wedges[:len(faces)] if len(faces) <= len(template.faces) \
        else np.concatenate([template.face_wedges, template.face_wedges[:1]])
    write_obj(path, vertices, faces, template.uvs if uvs else None, wedges if uvs else None)
    return path


# ------------------------------------------------------------------------ the fitting

def test_openings_recover_the_garments_axes(user_template):
    template = load_user_template(user_template)
    openings = tshirt_openings(template, user_template)
    # Our T-shirt was sewn z up, sleeves along x: the rows found are the turned axes.
    np.testing.assert_allclose(openings.rotation[2], TURN[:, 2], atol=0.05)
    assert abs(openings.rotation[0] @ TURN[:, 0]) > 0.99
    assert openings.waist.radius > openings.neck.radius > 0
    assert openings.sleeve_l.radius < openings.waist.radius


def test_fitted_mannequin_starts_clear_of_the_garment(user_template):
    template = load_user_template(user_template)
    openings = tshirt_openings(template, user_template)
    subjects = [get_subject("subject_00"), get_subject("subject_03")]
    dressings = fit_mannequin(template.vertices, openings, subjects, user_template)
    scales = [d.subject.girth / s.girth for d, s in zip(dressings, subjects, strict=True)]
    assert scales[0] == pytest.approx(scales[1])  # one body scale for every subject
    for dressing in dressings:
        body = dressing.subject
        pos, quat = body.geom_poses(dressing.pose)
        sdf = signed_distance(dressing.vertices, np.array([g[1] for g in body.geom_table]),
                              np.stack([g[5] for g in body.geom_table]), pos, quat)
        assert (sdf < CLEARANCE).mean() <= SNAG_SHARE
        assert (sdf < 0.03).mean() > 0.02  # and it hangs on the body, not beside it
        # The garment is moved, not resized: distances between vertices are the template's.
        np.testing.assert_allclose(
            np.linalg.norm(dressing.vertices - dressing.vertices[0], axis=1) * 1000.0,
            np.linalg.norm(template.vertices - template.vertices[0], axis=1), atol=1e-6)


# ------------------------------------------------------------------- the simulation

def test_frames_keep_the_templates_topology_and_uv_wedges(simulated, user_template, tmp_path):
    write_simulation(tmp_path / "data", simulated)
    data = load_garment(tmp_path / "data")
    given = Template.from_obj(user_template)
    np.testing.assert_array_equal(data.template.faces, given.faces)
    np.testing.assert_array_equal(data.template.face_wedges, given.face_wedges)
    np.testing.assert_allclose(data.template.uvs, given.uvs, atol=1e-6)
    assert len(data.template.seam_vertices) == len(given.seam_vertices) > 0
    assert data.vertices.shape == (18, given.n_vertices, 3)
    # Vertex order kept: each frame is the template deformed, edge lengths near the rest's.
    edges = np.unique(np.sort(given.faces[:, :2], axis=1), axis=0)
    rest = np.linalg.norm(np.diff(given.vertices[edges], axis=1), axis=-1)[:, 0]
    frame = np.linalg.norm(np.diff(data.vertices[5][edges], axis=1), axis=-1)[:, 0]
    assert np.median(np.abs(frame / rest - 1.0)) < 0.05
    assert data.meta["template"] == str(user_template)
    placement = np.asarray(data.meta["template_placement"])
    rest_sim = given.vertices @ placement[:3, :3].T + placement[:3, 3]
    np.testing.assert_allclose(rest_sim, simulated.rest_vertices, atol=1e-3)


def test_template_simulation_passes_the_quality_checks(simulated, tmp_path):
    write_simulation(tmp_path / "data", simulated)
    overall = write_quality(tmp_path / "data", tmp_path / "quality").iloc[-1]
    assert overall["finite"]
    assert overall["median_strain"] < 0.05
    assert overall["inside_share"] < 0.01
    assert overall["wrinkle_vs_rest"] > 1.0


@pytest.mark.skipif(not REAL.is_file(), reason="../shared/data/patterned_tshirt is absent")
def test_the_real_tshirt_fits_its_mannequin():
    template = load_user_template(REAL)
    assert template.n_vertices == 10186 and len(template.seam_vertices) == 373
    openings = tshirt_openings(template, REAL)
    dressing, = fit_mannequin(template.vertices, openings, [get_subject("subject_00")], REAL)
    assert 0.7 < dressing.subject.height < 1.3
    assert dressing.clearance >= CLEARANCE


# ------------------------------------------------------------------------ refusals

def test_bad_templates_are_refused_naming_the_file(user_template, tmp_path):
    template = Template.from_obj(user_template)
    cases = [
        (_write_variant(tmp_path / "no_uv.obj", template, uvs=False), "no UV"),
        (_write_variant(tmp_path / "metres.obj", template, vertices=template.vertices / 1000),
         "looks like metres; clothreg works in millimetres"),
        (_write_variant(tmp_path / "fin.obj", template, faces=np.concatenate(
            [template.faces, [[*template.faces[0, :2], template.faces[1, 2]]]])),
         "non-manifold"),
        (_write_variant(tmp_path / "doll.obj", template, vertices=template.vertices * 0.3),
         "cannot be fitted"),
    ]
    for path, words in cases:
        with pytest.raises(InputError, match=words) as caught:
            simulate("g", "tshirt1", TINY, 0, progress=False, template=str(path))
        assert str(path) in str(caught.value) and "\n" not in str(caught.value)
    with pytest.raises(ConfigError, match="T-shirt"):
        simulate("g", "skirt1", TINY, 0, progress=False, template=str(user_template))


def test_cli_refuses_a_metres_template_in_one_line(user_template, tmp_path):
    template = Template.from_obj(user_template)
    path = _write_variant(tmp_path / "metres.obj", template, vertices=template.vertices / 1000)
    proc = subprocess.run([sys.executable, "-m", "clothreg", "simulate", "--garment", "g",
                           "--pattern", "tshirt1", "--template", str(path),
                           "--out", str(tmp_path / "never")], capture_output=True, text=True)
    assert proc.returncode == 1
    assert "looks like metres" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "never").exists()


# ----------------------------------------------------------------- config and workflow

def test_schema_accepts_a_template_without_a_pattern():
    config = validate_config({"run": "x", "garments": {"a": {"source": "simulate",
                                                              "template": "shirt.obj"}}})
    assert config["garments"]["a"]["template"] == "shirt.obj"
    with pytest.raises(ConfigError, match="pattern"):
        validate_config({"run": "x", "garments": {"a": {"source": "simulate"}}})


def _dry_run(configfile: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    return subprocess.run([sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"),
                           "-n", "--nolock", "--configfile", str(configfile), *args],
                          cwd=REPO, capture_output=True, text=True, env=env, timeout=600)


@pytest.mark.skipif(not REAL.is_file(), reason="../shared/data/patterned_tshirt is absent")
def test_real_tshirt_config_dry_run_schedules_the_real_frames_as_its_test_set():
    # --forceall: the jobs are listed even where a results folder of this config exists
    result = _dry_run(REPO / "config" / "real_tshirt.yaml", "--forceall")
    out = result.stdout + result.stderr
    assert result.returncode == 0, out
    # the real frames are ingested (only the frame files), join real_tshirt's
    # normalisation (its test split, tests/test_capture.py) and nothing else is run on them
    capture = "results/real_tshirt/data/real_tshirt_capture"
    assert f"--pattern 'frame_*.ply' --units mm --garment real_tshirt_capture --out {capture}" \
        in out
    assert f"--capture {capture} --garment real_tshirt " in out
    jobs = [line.strip() for line in out.splitlines() if "real_tshirt_capture" in line
            and "wildcards:" in line]
    assert jobs == ["wildcards: garment=real_tshirt_capture"]


def test_missing_template_stops_the_dry_run_naming_it(tmp_path):
    config = yaml.safe_load((REPO / "config" / "real_tshirt.yaml").read_text())
    for garment in ("real_tshirt", "real_tshirt_capture"):  # as without ../shared
        config["garments"][garment]["template"] = str(tmp_path / "absent" / "template.obj")
    (tmp_path / "missing.yaml").write_text(yaml.safe_dump(config))
    result = _dry_run(tmp_path / "missing.yaml", "-q")
    assert result.returncode != 0
    lines = [ln for ln in (result.stdout + result.stderr).splitlines()
             if "absent/template.obj" in ln]
    assert lines and "no such file" in lines[0]
    assert "Traceback" not in result.stdout + result.stderr
