"""Embedded simulated dataset: patterns and seams, mannequin, clips, MuJoCo run, quality."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from clothreg.config import validate_config
from clothreg.dataset import GarmentData, load_garment
from clothreg.errors import ConfigError
from clothreg.sim.mannequin import SUBJECTS, envelope_subject, signed_distance
from clothreg.sim.motions import BASE_POSE, CLIPS, ORDINARY_CLIPS, RARE_CLIPS, VALIDATION_CLIPS
from clothreg.sim.patterns import PATTERNS, make_pattern, sew
from clothreg.sim.quality import unique_edges, write_quality
from clothreg.sim.settings import SimulationSettings
from clothreg.sim.simulate import resolve_settings, simulate, write_simulation
from clothreg.template import Template

TINY = SimulationSettings.from_dict({"resolution": 160, "subjects": ["subject_00"],
                                    "clips": ["arm_raise"], "frames_per_clip": 6, "fps": 5.0,
                                    "settle_s": 0.4})


@pytest.fixture(scope="module")
def tiny_runs():
    """The same tiny T-shirt simulated twice with one seed, once with another."""
    return [simulate("tshirt1", "tshirt1", TINY, seed, progress=False) for seed in (3, 3, 4)]


@pytest.fixture(scope="module")
def tiny_skirt():
    return simulate("skirt1", "skirt1", TINY.replace(clips=["walk"]), 0, progress=False)


# ----------------------------------------------------------------- patterns and seams

def _uv_area(uvs: np.ndarray, face_uvs: np.ndarray) -> np.ndarray:
    a, b, c = (uvs[face_uvs[:, k]] for k in range(3))
    return 0.5 * ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])


def _components(n: int, pairs: np.ndarray) -> int:
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[0]


@pytest.mark.parametrize("name", PATTERNS)
def test_panels_are_uv_islands_sewn_into_one_manifold(name):
    garment = sew(make_pattern(name, envelope_subject()), 400)
    template = Template.from_arrays(garment.vertices, garment.faces, garment.uvs,
                                    garment.face_uvs)
    assert 300 < template.n_vertices < 520
    # Each panel is one connected UV island and no wedge is shared between panels.
    wedge_panel = np.full(template.n_wedges, -1)
    for p in range(len(garment.panel_names)):
        fw = template.face_wedges[garment.face_panel == p]
        assert np.all(wedge_panel[np.unique(fw)] == -1)
        wedge_panel[np.unique(fw)] = p
        ids = np.unique(fw)
        remap = np.searchsorted(ids, fw)
        pairs = np.concatenate([remap[:, [0, 1]], remap[:, [1, 2]]])
        assert _components(len(ids), pairs) == 1
    # No overlapping UV triangles: one orientation everywhere, inside [0, 1], and the
    # islands' boxes are disjoint (an island's own triangles tile its panel polygon).
    area = _uv_area(template.uvs, template.face_wedges)
    assert np.all(area > 0)
    assert template.uvs.min() >= 0 and template.uvs.max() <= 1
    boxes = [(template.uvs[np.unique(template.face_wedges[garment.face_panel == p])].min(0),
              template.uvs[np.unique(template.face_wedges[garment.face_panel == p])].max(0))
             for p in range(len(garment.panel_names))]
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            overlap = np.minimum(boxes[i][1], boxes[j][1]) - np.maximum(boxes[i][0], boxes[j][0])
            assert np.any(overlap <= 0), (garment.panel_names[i], garment.panel_names[j])
    # Wedges consistent with the 3D mesh: every vertex has one wedge per panel it lies on.
    assert np.all(template.wedges_per_vertex >= 1)
    panels_of_vertex = [set() for _ in range(template.n_vertices)]
    for f, p in zip(template.faces, garment.face_panel, strict=True):
        for v in f:
            panels_of_vertex[v].add(int(p))
    np.testing.assert_array_equal(template.wedges_per_vertex,
                                  [len(s) for s in panels_of_vertex])
    assert len(template.seam_vertices) > 20
    # One manifold surface with the expected openings (Euler characteristic 2 - holes).
    edges = np.sort(np.concatenate([template.faces[:, [0, 1]], template.faces[:, [1, 2]],
                                    template.faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert counts.max() == 2
    holes = 4 if garment.kind == "tshirt" else 2  # neck, hem, cuffs / waist, hem
    chi = template.n_vertices - len(unique_edges(template.faces)) + len(template.faces)
    assert chi == 2 - holes
    assert _components(template.n_vertices, unique_edges(template.faces)) == 1


def test_skirt_waist_is_attached_and_tshirt_is_not():
    skirt = sew(make_pattern("skirt1", envelope_subject()), 400)
    shirt = sew(make_pattern("tshirt1", envelope_subject()), 400)
    assert len(shirt.attached) == 0
    z = skirt.vertices[:, 2]
    assert len(skirt.attached) >= 8
    np.testing.assert_allclose(z[skirt.attached], z.max())
    assert np.ptp(sew(make_pattern("skirt2", envelope_subject()), 400).vertices[:, 2]) > np.ptp(z)


def test_sewn_garment_clears_every_subject():
    """The garment is cut around the envelope: it starts outside every body."""
    for name in ("tshirt1", "skirt1"):
        garment = sew(make_pattern(name, envelope_subject()), 600)
        for subject in SUBJECTS.values():
            types = np.array([g[1] for g in subject.geom_table])
            sizes = np.stack([g[5] for g in subject.geom_table])
            pos, quat = subject.geom_poses({} if name == "tshirt1" else BASE_POSE)
            env_anchor = (envelope_subject().rest_joints()["shoulder_l"][2] if name == "tshirt1"
                          else envelope_subject().waist_height())
            anchor = (subject.rest_joints()["shoulder_l"][2] if name == "tshirt1"
                      else subject.waist_height())
            v = garment.vertices + np.array([0.0, 0.0, anchor - env_anchor])
            assert (signed_distance(v, types, sizes, pos, quat) < 0).mean() < 0.002


# ---------------------------------------------------------------- mannequin and clips

def test_subjects_differ_in_height_and_girth():
    heights = {s.rest_joints()["head"][2] for s in SUBJECTS.values()}
    chests = {round(float(s.chest_radii()[0]), 4) for s in SUBJECTS.values()}
    assert len(SUBJECTS) >= 4 and len(heights) >= 4 and len(chests) >= 4


def _axis_rotation(axis: int, degrees: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(degrees)), np.sin(np.deg2rad(degrees))
    i, j = (axis + 1) % 3, (axis + 2) % 3  # cyclic: y turns z towards x
    rotation = np.eye(3)
    rotation[i, i], rotation[i, j], rotation[j, i], rotation[j, j] = c, -s, s, c
    return rotation


def _quat_matrix(wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = wxyz / np.linalg.norm(wxyz)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def test_geom_poses_follow_the_documented_joint_convention():
    """Rz @ Rx @ Ry per joint in its parent's frame, y and z mirrored on "_r" joints, each
    geom's world pose its joint's frame times its local pose: checked against plain
    matrices, one joint and one geom at a time."""
    from clothreg.sim.mannequin import JOINTS

    rng = np.random.default_rng(3)
    subject = SUBJECTS["subject_02"]
    pose = {name: tuple(rng.uniform(-90, 90, 3)) for name in JOINTS}
    pose["root_pos"] = (0.1, -0.05, 0.02)
    rest, world = subject.forward({}), {}
    for name, (parent, _) in JOINTS.items():
        rx, ry, rz = pose[name]
        if name.endswith("_r"):
            ry, rz = -ry, -rz
        local = np.eye(4)
        local[:3, :3] = _axis_rotation(2, rz) @ _axis_rotation(0, rx) @ _axis_rotation(1, ry)
        local[:3, 3] = rest[name][:3, 3] - (rest[parent][:3, 3] if parent else 0.0)
        if parent is None:
            local[:3, 3] += pose["root_pos"]
        world[name] = local if parent is None else world[parent] @ local
    for name, frame in subject.forward(pose).items():
        np.testing.assert_allclose(frame, world[name], atol=1e-12)
    pos, quat = subject.geom_poses(pose)
    for g, (_, _, joint, local_pos, local_quat, _) in enumerate(subject.geom_table):
        np.testing.assert_allclose(pos[g], world[joint][:3, :3] @ local_pos + world[joint][:3, 3],
                                   atol=1e-12)
        np.testing.assert_allclose(_quat_matrix(quat[g]),
                                   world[joint][:3, :3] @ _quat_matrix(local_quat), atol=1e-12)


def _pose_vector(pose: dict) -> np.ndarray:
    joints = sorted(set(pose) - {"root_pos"})
    return np.concatenate([np.asarray(pose.get(j, (0, 0, 0)), float) for j in joints])


def test_clips_are_smooth_start_at_base_pose_and_rare_ones_are_outside():
    assert len(ORDINARY_CLIPS) >= 6
    subject = SUBJECTS["subject_00"]
    base_pos, _ = subject.geom_poses(BASE_POSE)
    samples = {}
    for name, clip in CLIPS.items():
        u = np.linspace(0, 1, 201)
        positions = np.stack([subject.geom_poses(clip(t))[0] for t in u])
        np.testing.assert_allclose(positions[0], base_pos, atol=1e-9)
        np.testing.assert_allclose(positions[-1], base_pos, atol=1e-9)
        step = np.linalg.norm(np.diff(positions, axis=0), axis=-1).max()
        assert step < 0.05, name  # metres per 1/200 of a clip: no jumps
        samples[name] = positions.reshape(len(u), -1)
    ordinary = np.concatenate([samples[c] for c in ORDINARY_CLIPS])
    def farthest(clip, others):
        return np.linalg.norm(samples[clip][:, None] - others[None], axis=-1).min(1).max()

    for kind, rare in RARE_CLIPS.items():
        held = VALIDATION_CLIPS[kind]
        # The rare clips' extreme poses are far (> 0.5 m summed geom motion) from any
        # ordinary pose, and the validation clip is not the test clip again.
        assert farthest(rare, ordinary) > 0.5, kind
        assert farthest(held, ordinary) > 0.5, kind
        assert farthest(held, samples[rare]) > 0.3, kind


# ------------------------------------------------------------------------- simulation

def test_same_seed_same_arrays(tiny_runs):
    a, b, c = tiny_runs
    np.testing.assert_array_equal(a.data.vertices, b.data.vertices)
    np.testing.assert_array_equal(a.data.template.vertices, b.data.template.vertices)
    assert not np.array_equal(a.data.vertices, c.data.vertices)


def test_written_dataset_format(tiny_runs, tmp_path):
    result = tiny_runs[0]
    write_simulation(tmp_path / "tshirt1", result)
    data = load_garment(tmp_path / "tshirt1")
    assert data.vertices.dtype == np.float32
    assert data.vertices.shape == (18, data.template.n_vertices, 3)
    assert data.template.n_wedges > data.template.n_vertices  # seams survive the OBJ
    frames = data.frames
    assert list(frames["frame"]) == list(range(18))
    # The ordinary clip, the validation clip, then the rare test clip.
    assert list(dict.fromkeys(frames["clip"])) == ["arm_raise", "arms_diagonal_overhead",
                                                   "arms_crossed_overhead"]
    assert frames["extrapolation"].dtype == bool
    assert frames["extrapolation"].tolist() == [False] * 12 + [True] * 6
    assert frames["validation"].tolist() == [False] * 6 + [True] * 6 + [False] * 6
    assert frames["source"].iloc[0] == "sim:arm_raise:subject_00"
    assert data.meta["units"] == "mm" and data.meta["source"] == "clothreg.sim mujoco"
    # Millimetres: a T-shirt is some 500-900 mm wide with its sleeves.
    width = np.ptp(data.template.vertices[:, 0])
    assert 400 < width < 1000


def _quality(result, tmp_path):
    folder = tmp_path / "data"
    write_simulation(folder, result)
    summary = write_quality(folder, tmp_path / "quality")
    assert (tmp_path / "quality" / "render_front.png").stat().st_size > 5000
    frames = pd.read_parquet(tmp_path / "quality" / "frames.parquet")
    assert len(frames) == len(result.data.vertices)
    return summary.iloc[-1]


@pytest.mark.parametrize("which", ["tshirt", "skirt"])
def test_quality_thresholds(which, tiny_runs, tiny_skirt, tmp_path):
    result = tiny_runs[0] if which == "tshirt" else tiny_skirt
    overall = _quality(result, tmp_path)
    assert overall["finite"]
    assert overall["median_strain"] < 0.05
    assert overall["inside_share"] < 0.01
    # Folds: the mean dihedral angle clearly above the smooth sewn rest shape's.
    assert overall["wrinkle_vs_rest"] > 1.15


def test_quality_detects_a_garment_inside_the_body(tiny_runs, tmp_path):
    """The penetration measure is real: shrinking the garment onto the body trips it."""
    original = tiny_runs[0]
    center = original.data.vertices.mean(axis=1, keepdims=True)
    shrunk = (center + 0.5 * (original.data.vertices - center)).astype(np.float32)
    data = GarmentData(original.data.template, shrunk, original.data.frames, original.data.meta)
    overall = _quality(dataclasses.replace(original, data=data), tmp_path)
    assert overall["inside_share"] > 0.05
    assert overall["median_strain"] > 0.3


# --------------------------------------------------------------------------- bad input

def test_unknown_clip_pattern_or_subject_stop_clearly():
    with pytest.raises(ConfigError, match="unknown motion clip 'moonwalk'"):
        resolve_settings(SimulationSettings.from_dict({"clips": ["moonwalk"]}), "tshirt1")
    with pytest.raises(ConfigError, match="'dress1' has no sewing pattern"):
        resolve_settings(SimulationSettings(), "dress1")
    with pytest.raises(ConfigError, match="unknown subject"):
        resolve_settings(SimulationSettings.from_dict({"subjects": ["subject_99"]}), "skirt1")


@pytest.mark.parametrize("block,words", [
    ({"materials": {"tshirt1": {"yuong": 1.0}}}, r"materials\.tshirt1: unknown keys \['yuong'\]"),
    ({"materials": {"dress": {"young": 1.0}}}, "not a sewing pattern"),
    ({"materials": {"skirt1": {"friction": "high"}}}, "friction: 'high'"),
    ({"clips": {"tshirt": "walk"}}, "simulation.clips"),
    ({"extrapolation_clip": {"dress": "walk"}}, "unknown garment kinds"),
    ({"subjects": []}, "subjects: is empty"),
    ({"dt": 0.1}, r"simulation\.dt: 0\.1 must be <= 0\.01"),
])
def test_simulation_settings_refuse_bad_values(block, words):
    with pytest.raises(ConfigError, match=words):
        SimulationSettings.from_dict(block)


def test_schema_refuses_bad_simulation_config():
    good = {"run": "x", "garments": {"a": {"source": "simulate", "pattern": "skirt2"}},
            "simulation": {"clips": {"skirt": ["walk"]}}}
    validated = validate_config(good)
    assert validated["simulation"]["dt"] == pytest.approx(0.004)
    with pytest.raises(ConfigError, match="pattern"):
        validate_config({"run": "x", "garments": {"a": {"source": "simulate"}}})
    with pytest.raises(ConfigError, match="pattern"):
        validate_config({"run": "x", "garments": {"a": {"source": "simulate",
                                                        "pattern": "dress"}}})
    with pytest.raises(ConfigError, match="clips"):
        validate_config({"run": "x", "garments": {"a": {"source": "simulate",
                                                        "pattern": "skirt1"}},
                         "simulation": {"clips": ["moonwalk"]}})


def test_cli_bad_clip_is_one_line_error(tmp_path):
    out = tmp_path / "never"
    proc = subprocess.run([sys.executable, "-m", "clothreg", "simulate", "--garment", "g",
                           "--pattern", "tshirt1", "--settings", '{"clips": ["moonwalk"]}',
                           "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 1
    assert "unknown motion clip 'moonwalk'" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()
