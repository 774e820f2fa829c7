"""Scan synthesis: pyrender set-up, renderer vs open3d raycasting, fusion quality, noise,
bad input, and the stage end to end on a tiny garment."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pandas as pd
import pytest
import yaml

from clothreg.errors import InputError
from clothreg.scans import RigSettings, ScanSet, add_noise, build_rig, load_scans, save_scans
from clothreg.scans.fusion import check_mesh, fuse_depths
from clothreg.scans.noise import noise_rng
from clothreg.scans.quality import point_to_surface_distances, scan_quality
from clothreg.scans.raycast import raycast_depth
from clothreg.template import Template

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL_RIG = RigSettings(width=96, height=96, fx=120.0, fy=120.0, distance_mm=1500.0)


def tube_template(n_around: int = 40, n_up: int = 14, radius: float = 150.0,
                  height: float = 400.0) -> Template:
    """An open cylinder (a skirt-like tube, z up) with one UV seam."""
    theta = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    z = np.linspace(0, height, n_up)
    t, h = np.meshgrid(theta, z, indexing="xy")
    vertices = np.stack([radius * np.cos(t), radius * np.sin(t), h], -1).reshape(-1, 3)
    idx = np.arange(n_up * n_around).reshape(n_up, n_around)
    nxt = np.roll(idx, -1, axis=1)
    quads = np.stack([idx[:-1], nxt[:-1], nxt[1:], idx[1:]], -1).reshape(-1, 4)
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    # UVs: column j -> u = j / n_around; the seam column gets a second wedge at u = 1.
    uv_grid = np.stack([np.arange(n_around + 1)[None].repeat(n_up, 0) / n_around,
                        np.arange(n_up)[:, None].repeat(n_around + 1, 1) / (n_up - 1)], -1)
    uv_idx = np.arange(n_up * (n_around + 1)).reshape(n_up, n_around + 1)
    uq = np.stack([uv_idx[:-1, :-1], uv_idx[:-1, 1:], uv_idx[1:, 1:], uv_idx[1:, :-1]],
                  -1).reshape(-1, 4)
    face_uvs = np.concatenate([uq[:, [0, 1, 2]], uq[:, [0, 2, 3]]])
    return Template.from_arrays(vertices, faces, uv_grid.reshape(-1, 2), face_uvs)


def wrinkled(template: Template, phase: float = 0.0) -> np.ndarray:
    v = template.vertices
    theta = np.arctan2(v[:, 1], v[:, 0])
    r = 1.0 + 0.06 * np.sin(8 * theta + phase) * (v[:, 2] / 400.0)
    return np.stack([v[:, 0] * r, v[:, 1] * r, v[:, 2]], 1).astype(np.float32)


def demo_scans_block() -> dict:
    with open(os.path.join(REPO, "config", "config.yaml")) as fh:
        config = yaml.safe_load(fh)
    return config["scans"]


def demo_rig() -> RigSettings:
    return RigSettings.from_dict(demo_scans_block()["rig"] | {"up_axis": "auto"})


@pytest.fixture(scope="module")
def renderer_factory():
    from clothreg.scans.render import DepthRenderer

    made = []

    def make(rig):
        made.append(DepthRenderer(rig, "osmesa"))
        return made[-1]

    yield make
    for renderer in made:
        renderer.close()


@pytest.fixture(scope="module")
def tshirt_frame(real_tshirt):
    """The real T-shirt frame, Procrustes-aligned to the template (the normalised frame)."""
    import trimesh

    from clothreg.procrustes import apply_rigid, kabsch

    template = Template.from_obj(real_tshirt / "template.obj")
    frame = np.asarray(trimesh.load(real_tshirt / "frame_4046.ply", process=False).vertices)
    rot, trans = kabsch(frame, template.vertices)
    return template, apply_rigid(frame, rot, trans).astype(np.float32)


# The real T-shirt's capture frame has y pointing down (neck at low y).
TSHIRT_UP = "-y"


def test_pyrender_setup_renders_a_plane_offscreen(renderer_factory):
    from importlib.metadata import version

    import OpenGL
    import pyrender

    def release(name):
        return tuple(int(x) for x in version(name).split(".")[:3])

    # pyrender without its pins, beside the versions that work on Python 3.11.
    assert tuple(int(x) for x in OpenGL.__version__.split(".")[:3]) >= (3, 1, 7)
    assert pyrender.__version__ == "0.1.45"
    assert release("networkx") >= (3, 0, 0) and release("pyglet") < (2, 0, 0)
    import freetype  # noqa: F401  (pyrender's text rendering needs it at import time)
    import imageio  # noqa: F401
    # A plane filling the view of one camera 3 m above it: depth is 3000 mm everywhere.
    plane = np.array([[-1500, -1500, 0], [1500, -1500, 0], [1500, 1500, 0], [-1500, 1500, 0.]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    rig = build_rig(plane, RigSettings(side_cameras=0, top_cameras=1, distance_mm=3000.0,
                                       width=32, height=24, fx=40.0, fy=40.0), "z")
    depth = renderer_factory(rig).render(plane, faces)
    assert depth.shape == (1, 24, 32)
    np.testing.assert_allclose(depth[0], 3000.0, atol=0.1)


def test_rig_six_around_at_mid_height_and_one_above():
    template = tube_template()
    rig = build_rig(template.vertices, RigSettings(), "z")
    center = (template.vertices.min(0) + template.vertices.max(0)) / 2
    offsets = rig.centers - center
    assert rig.num_cameras == 7
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), 1500.0)
    np.testing.assert_allclose(offsets[:6, 2], 0.0, atol=1e-9)  # mid height
    np.testing.assert_allclose(offsets[6], [0, 0, 1500.0])  # above
    azimuths = np.sort(np.degrees(np.arctan2(offsets[:6, 1], offsets[:6, 0])) % 360)
    np.testing.assert_allclose(np.diff(azimuths), 60.0)
    # Every camera looks at the centre (OpenCV +z axis).
    forward = rig.poses_cv[:, :3, 2]
    np.testing.assert_allclose(np.einsum("ij,ij->i", forward, -offsets / 1500.0), 1.0)


def renderer_agreement(renderer_factory, vertices, faces, rig):
    gl = renderer_factory(rig).render(vertices, faces)
    reference = raycast_depth(vertices, faces, rig)
    both = (gl > 0) & (reference > 0)
    return gl, reference, both


def test_pyrender_agrees_with_open3d_raycasting_on_a_tube(renderer_factory):
    template = tube_template()
    vertices = wrinkled(template)
    rig = build_rig(template.vertices, SMALL_RIG, "z")
    gl, reference, both = renderer_agreement(renderer_factory, vertices, template.faces, rig)
    assert both.sum() > 0.9 * (reference > 0).sum() > 1000
    assert np.median(np.abs(gl - reference)[both]) < 0.5


def test_pyrender_agrees_with_open3d_raycasting_on_the_real_tshirt(renderer_factory,
                                                                   tshirt_frame):
    template, frame = tshirt_frame
    rig = build_rig(template.vertices, demo_rig(), TSHIRT_UP)
    gl, reference, both = renderer_agreement(renderer_factory, frame, template.faces, rig)
    assert both.sum() > 0.9 * (reference > 0).sum()
    assert np.median(np.abs(gl - reference)[both]) < 0.5
    # A half-pixel slip of either side's convention would put most pixels off by more.
    assert np.mean(np.abs(gl - reference)[both] < 0.5) > 0.95


def test_fused_tshirt_scan_covers_part_of_the_surface_accurately(renderer_factory,
                                                                  tshirt_frame):
    template, frame = tshirt_frame
    block = demo_scans_block()
    rig = build_rig(template.vertices, demo_rig(), TSHIRT_UP)
    depths = renderer_factory(rig).render(frame, template.faces)
    points, normals = fuse_depths(depths, rig, block["points"], block["voxel_mm"],
                                  np.random.default_rng(0), block["normal_neighbours"],
                                  normals=block["normals"])
    assert points.shape == normals.shape == (block["points"], 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-4)
    quality = scan_quality(points, frame, template.faces)
    assert 0.40 <= quality["coverage"] <= 0.90, quality
    assert quality["within_1mm"] >= 0.99, quality


@pytest.mark.parametrize("pattern", ["tshirt1", "skirt1"])
def test_demo_garments_coverage_and_accuracy(renderer_factory, pattern):
    """The demo's simulated garments (their sewn shape at the demo resolution), scanned
    with the demo settings."""
    from clothreg.sim.mannequin import envelope_subject
    from clothreg.sim.patterns import make_pattern, sew

    with open(os.path.join(REPO, "config", "config.yaml")) as fh:
        resolution = yaml.safe_load(fh)["simulation"]["resolution"]
    garment = sew(make_pattern(pattern, envelope_subject()), resolution)
    vertices = (garment.vertices * 1000.0).astype(np.float32)  # metres -> mm, z up
    block = demo_scans_block()
    rig = build_rig(vertices, demo_rig(), "z")
    depths = renderer_factory(rig).render(vertices, garment.faces)
    points, _ = fuse_depths(depths, rig, block["points"], block["voxel_mm"],
                            np.random.default_rng(0), normals=block["normals"])
    quality = scan_quality(points, vertices, garment.faces)
    assert 0.40 <= quality["coverage"] <= 0.90, quality
    assert quality["within_1mm"] >= 0.99, quality


@pytest.mark.parametrize("method", ["image", "knn"])
def test_normals_point_toward_the_seeing_camera(renderer_factory, method):
    template = tube_template()
    vertices = wrinkled(template, phase=1.0)
    # One camera: every point is seen by it.
    rig = build_rig(template.vertices, RigSettings(side_cameras=1, top_cameras=0,
                                                   width=128, height=128, fx=160, fy=160), "z")
    depths = renderer_factory(rig).render(vertices, template.faces)
    points, normals = fuse_depths(depths, rig, 1000, 3.0, np.random.default_rng(0), 12,
                                  normals=method)
    to_camera = rig.centers[0] - points
    assert np.mean(np.einsum("ij,ij->i", normals, to_camera) > 0) > 0.99
    # And they are the surface's normals: compare with the nearest triangle's.
    import trimesh

    mesh = trimesh.Trimesh(vertices, template.faces, process=False)
    _, _, triangle = trimesh.proximity.closest_point(mesh, points)
    cosine = np.abs(np.einsum("ij,ij->i", normals, mesh.face_normals[triangle]))
    assert np.median(cosine) > 0.98
    # Only the near side of the tube is seen: the inside and the far side are missing.
    assert np.all(point_to_surface_distances(points, vertices, template.faces) < 1.0)
    forward = rig.poses_cv[0, :3, 2]
    assert np.mean(points @ forward < (vertices @ forward).mean()) > 0.95  # the near half


def test_voxel_average_merges_points_of_a_voxel():
    from clothreg.scans.fusion import voxel_average

    points = np.array([[0.1, 0.1, 0.1], [0.9, 0.9, 0.9], [5.5, 0.2, 0.2]])
    normals = np.array([[0, 0, 1.0], [0, 1.0, 0], [1.0, 0, 0]])
    merged, averaged = voxel_average(points, normals, 2.0)
    order = np.argsort(merged[:, 0])
    np.testing.assert_allclose(merged[order], [[0.5, 0.5, 0.5], [5.5, 0.2, 0.2]])
    np.testing.assert_allclose(averaged[order], [[0, 0.5, 0.5], [1.0, 0, 0]])


@pytest.mark.parametrize("sigma", [1, 2, 3, 4, 5])
def test_gaussian_noise_statistics(sigma):
    points = np.zeros((20, 2000, 3), np.float32)
    noisy = add_noise(points, "gaussian", sigma, noise_rng(0, "g", "gaussian", sigma))
    assert abs(noisy.std() - sigma) < 0.05 * sigma
    assert abs(noisy.mean()) < 0.05 * sigma


@pytest.mark.parametrize("b", [3, 4, 5])
def test_laplace_noise_statistics(b):
    points = np.zeros((20, 2000, 3), np.float32)
    noisy = add_noise(points, "laplace", b, noise_rng(0, "g", "laplace", b))
    assert abs(noisy.std() - np.sqrt(2) * b) < 0.05 * np.sqrt(2) * b  # Laplace: sd = sqrt(2) b
    assert abs(np.abs(noisy).mean() - b) < 0.05 * b  # and E|x| = b


def test_noise_is_seeded():
    points = np.zeros((2, 50, 3), np.float32)
    a = add_noise(points, "gaussian", 2, noise_rng(0, "g", "gaussian", 2))
    b = add_noise(points, "gaussian", 2, noise_rng(0, "g", "gaussian", 2))
    c = add_noise(points, "gaussian", 3, noise_rng(0, "g", "gaussian", 3))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a / 2, c / 3)
    with pytest.raises(ValueError, match="unknown noise kind"):
        add_noise(points, "uniform", 1, np.random.default_rng(0))


def test_bad_meshes_are_refused_naming_the_frame():
    template = tube_template()
    with pytest.raises(InputError, match="frame 7: empty mesh"):
        check_mesh(np.zeros((0, 3)), template.faces, "frame 7")
    with pytest.raises(InputError, match="frame 3: degenerate"):
        check_mesh(np.ones_like(template.vertices), template.faces, "frame 3")
    with pytest.raises(InputError, match=r"frame 4: .*NaN"):
        bad = template.vertices.copy()
        bad[0, 0] = np.nan
        check_mesh(bad, template.faces, "frame 4")


def test_rig_that_sees_nothing_is_refused(renderer_factory):
    template = tube_template()
    rig = build_rig(template.vertices, SMALL_RIG, "z")
    far_away = template.vertices + np.array([0.0, 0.0, 1.0e5])
    depths = renderer_factory(rig).render(far_away, template.faces)
    assert not depths.any()
    with pytest.raises(InputError, match=r"frame 12: the camera rig sees nothing"):
        fuse_depths(depths, rig, 100, 3.0, np.random.default_rng(0), where="frame 12")
    depths = renderer_factory(rig).render(template.vertices, template.faces)
    with pytest.raises(InputError, match=r"frame 1: .* under half of scans\.points") as info:
        fuse_depths(depths, rig, 10**6, 3.0, np.random.default_rng(0), where="frame 1")
    # Between P/2 and P fused points: all of them are kept, and repeats make up P.
    seen = int(re.search(r"sees only (\d+) points", str(info.value)).group(1))
    points, _ = fuse_depths(depths, rig, seen * 3 // 2, 3.0, np.random.default_rng(0))
    assert len(points) == seen * 3 // 2
    assert len(np.unique(points, axis=0)) == seen


def test_scan_set_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    scans = ScanSet(np.array([4, 9]), rng.normal(size=(2, 5, 3)).astype(np.float32),
                    rng.normal(size=(2, 5, 3)).astype(np.float32),
                    {"split": np.array(["interpolation", "extrapolation"])})
    save_scans(tmp_path / "s.npz", scans)
    loaded = load_scans(tmp_path / "s.npz")
    np.testing.assert_array_equal(loaded.frames, [4, 9])
    np.testing.assert_array_equal(loaded.get(9)[0], scans.points[1])
    assert loaded.extra["split"][1] == "extrapolation"
    with pytest.raises(KeyError, match="frame 5"):
        loaded.get(5)
    np.savez(tmp_path / "bad.npz", frames=np.arange(2))
    with pytest.raises(InputError, match="lacks arrays"):
        load_scans(tmp_path / "bad.npz")


def tiny_garment(folder, n_frames: int = 30, break_frame: int | None = None):
    from clothreg.dataset import GarmentData, write_garment

    template = tube_template()
    vertices = np.stack([wrinkled(template, 0.2 * i) for i in range(n_frames)])
    if break_frame is not None:
        vertices[break_frame] = vertices[break_frame].mean(axis=0)  # collapsed to a point
    clips = ["walk"] * (n_frames - 6) + ["rare"] * 6
    frames = pd.DataFrame({"frame": np.arange(n_frames), "clip": clips, "subject": "s0",
                           "source": "test", "extrapolation": np.array(clips) == "rare"})
    write_garment(folder, GarmentData(template, vertices, frames, {"up_axis": "z"}))


def run_stage(tmp_path, monkeypatch, data_dir, out_dir, extra=()):
    from clothreg.cli import main
    from clothreg.splits import SplitSettings, write_splits

    monkeypatch.setenv("CLOTHREG_RESULTS", str(tmp_path / "results"))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    write_splits(data_dir / "frames.parquet", tmp_path / "splits.parquet",
                 settings=SplitSettings(stride=10))
    settings = {"points": 400, "train_frames": 5, "quality_every": 2,
                "rig": {"width": 96, "height": 96, "fx": 120, "fy": 120}}
    return main(["scans", "--data", str(data_dir), "--splits", str(tmp_path / "splits.parquet"),
                 "--out-dir", str(out_dir), "--settings", json.dumps(settings),
                 "--garment", "tube", *extra])


def test_stage_end_to_end_on_a_tiny_garment(tmp_path, monkeypatch, logged_params):
    from clothreg.cli import main

    tiny_garment(tmp_path / "data")
    out = tmp_path / "scans"
    assert run_stage(tmp_path, monkeypatch, tmp_path / "data", out) == 0
    # Its MLflow run records what the rendering read, not the noise levels.
    params = logged_params()["scans/tube"]
    assert params["settings.points"] == "400" and params["settings.rig.width"] == "96"
    assert not [name for name in params if name.startswith("settings.noise")]
    assert params["seed"] == "0" and not {"command", "fills_folder"} & set(params)
    test, train = load_scans(out / "test.npz"), load_scans(out / "train.npz")
    # 24 ordinary frames, every 10th -> 0, 10, 20; the rare clip is 24..29.
    np.testing.assert_array_equal(test.frames, [0, 10, 20, 24, 25, 26, 27, 28, 29])
    assert list(test.extra["split"][:3]) == ["interpolation"] * 3
    assert len(train) == 5 and not set(train.frames) & set(test.frames)
    assert test.points.shape == (9, 400, 3) and test.points.dtype == np.float32
    assert str(test.extra["up_axis"]) == "z"
    quality = pd.read_parquet(out / "quality.parquet")
    assert len(quality) > 0 and (quality["within_1mm"] >= 0.99).all()
    # Points are on the frame they claim to be (not another frame's surface).
    template = tube_template()
    for frame in (10, 27):
        distances = point_to_surface_distances(test.get(frame)[0],
                                               wrinkled(template, 0.2 * frame), template.faces)
        assert np.percentile(distances, 99) < 1.0
    # Noise variant of the test set.
    assert main(["noise", "--scans", str(out / "test.npz"), "--out", str(out / "n.npz"),
                 "--kind", "laplace", "--level", "3", "--garment", "tube"]) == 0
    noisy = load_scans(out / "n.npz")
    np.testing.assert_array_equal(noisy.frames, test.frames)
    assert abs(np.abs(noisy.points - test.points).mean() - 3.0) < 0.3
    np.testing.assert_allclose(np.linalg.norm(noisy.normals, axis=-1), 1.0, atol=1e-4)


def test_stage_writes_nothing_when_a_frame_is_bad(tmp_path, monkeypatch, capsys):
    tiny_garment(tmp_path / "data", break_frame=20)
    out = tmp_path / "scans"
    assert run_stage(tmp_path, monkeypatch, tmp_path / "data", out) == 1
    assert "frame 20" in capsys.readouterr().err
    assert not (out / "test.npz").exists() and not (out / "train.npz").exists()


def test_backend_choice_is_checked():
    from clothreg.errors import ConfigError
    from clothreg.scans.render import import_pyrender

    with pytest.raises(ConfigError, match="not one of"):
        import_pyrender("vulkan")
    # This process already runs OpenGL on OSMesa: switching platform is refused clearly.
    import_pyrender("osmesa")
    with pytest.raises(ConfigError, match="already loaded OpenGL"):
        import_pyrender("egl")


def test_bad_rig_config_is_refused(tmp_path, monkeypatch, capsys):
    from clothreg.cli import main
    from clothreg.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown keys"):
        RigSettings.from_dict({"cameras": 7})
    with pytest.raises(ConfigError, match="inside the garment"):
        build_rig(tube_template().vertices, RigSettings(distance_mm=100.0), "z")
    with pytest.raises(ConfigError, match="up_axis"):
        build_rig(tube_template().vertices, RigSettings(), "w")
    tiny_garment(tmp_path / "data", n_frames=8)
    rc = main(["scans", "--data", str(tmp_path / "data"), "--splits", "x.parquet",
               "--out-dir", str(tmp_path / "out"), "--settings", "{not json"])
    assert rc == 1 and "--settings: not valid JSON" in capsys.readouterr().err
    rc = main(["scans", "--data", str(tmp_path / "data"), "--splits", "x.parquet",
               "--out-dir", str(tmp_path / "out"), "--settings", '{"rig": {"up_axis": "w"}}'])
    assert rc == 1 and "scans.rig.up_axis" in capsys.readouterr().err


def test_renderer_reuses_its_shader_programs(renderer_factory):
    """pyrender's own cache misses on OSMesa (a new program per render, never freed)."""
    template = tube_template()
    rig = build_rig(template.vertices, SMALL_RIG, "z")
    renderer = renderer_factory(rig)
    for phase in range(5):
        renderer.render(wrinkled(template, phase), template.faces)
    programs = renderer._renderer._renderer._program_cache._program_cache
    assert 1 <= len(programs) <= 2  # one depth program (per primitive kind), not 5 x 7
