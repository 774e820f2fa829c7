"""Registration stage: sharding invariance, a user's scan, and bad scans."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import trimesh
from conftest import deforming_sequence

from clothreg.atomic import OUTPUT_MARKER
from clothreg.cli import main
from clothreg.dataset import GarmentData, write_garment
from clothreg.evaluation import evaluate
from clothreg.metrics import area_weighted_vertex_normals
from clothreg.procrustes import apply_rigid
from clothreg.registration.stage import RegistrationSettings, register_shard_stage
from clothreg.scans import ScanSet, load_scans, save_scans

SETTINGS = {"sample_steps": 6, "tau": 3, "final_repeats": 1, "batch_frames": 2}


@pytest.fixture(scope="module")
def garment_case(tiny_prior, tmp_path_factory):
    _, template = tiny_prior
    work = tmp_path_factory.mktemp("garment")
    truth = deforming_sequence(template, n_frames=6).astype(np.float32)
    frames = pd.DataFrame({"frame": range(6), "clip": "c", "subject": "s",
                           "source": [f"{i}" for i in range(6)]})
    write_garment(work / "normalized", GarmentData(template, truth, frames),
                  extra={"rotations": np.tile(np.eye(3), (6, 1, 1)),
                         "translations": np.zeros((6, 3))})
    splits = frames.assign(split=["train", "interpolation", "interpolation", "extrapolation",
                                  "extrapolation", "interpolation"])
    splits.to_parquet(work / "splits.parquet")
    normals = np.stack([area_weighted_vertex_normals(v, template.faces) for v in truth])
    save_scans(work / "test.npz", ScanSet(np.arange(6), truth, normals.astype(np.float32)))
    rng = np.random.default_rng(0)
    np.savez(work / "coarse.npz", frames=np.arange(6),
             targets=(truth + rng.normal(scale=3.0, size=truth.shape)).astype(np.float32))
    return work, truth


def run_shards(prior_dir, work, frames_per_job: int, tag: str) -> pd.DataFrame:
    settings = RegistrationSettings.from_dict(SETTINGS)
    outs = []
    for shard in range(int(np.ceil(5 / frames_per_job))):
        out = work / f"{tag}_{shard}.npz"
        register_shard_stage(prior_dir, work / "test.npz", work / "splits.parquet",
                             work / "normalized", shard, frames_per_job, settings, seed=3,
                             out=out, mesh_dir=work / f"{tag}_meshes_{shard}",
                             coarse_path=work / "coarse.npz")
        outs.append(out)
    from clothreg.dataset import load_garment

    truth = load_garment(work / "normalized")
    scans = load_scans(work / "test.npz")
    return evaluate("ours", "grid", outs, truth.vertices, truth.template.faces,
                    pd.read_parquet(work / "splits.parquet"),
                    {int(f): scans.get(f)[0] for f in scans.frames})


def test_sharded_run_gives_the_same_metrics(tiny_prior, garment_case):
    prior_dir, _ = tiny_prior
    work, _ = garment_case
    whole = run_shards(prior_dir, work, 5, "whole")
    sharded = run_shards(prior_dir, work, 2, "sharded")
    assert list(whole["frame"]) == [1, 2, 3, 4, 5] == list(sharded["frame"])
    assert set(whole["split"]) == {"interpolation", "extrapolation"}
    for column in ("E_v", "E_pt", "E_ps"):
        np.testing.assert_allclose(whole[column], sharded[column], atol=1e-3)
    meshes = sorted(p.name for p in (work / "sharded_meshes_0").iterdir())
    assert meshes == [OUTPUT_MARKER, "frame_000001_normalized.ply", "frame_000001_world.ply",
                      "frame_000002_normalized.ply", "frame_000002_world.ply"]


def test_keypoint_variant_needs_no_coarse_targets(tiny_prior, garment_case):
    prior_dir, template = tiny_prior
    work, _ = garment_case
    settings = RegistrationSettings.from_dict({**SETTINGS, "keypoints": 20})
    register_shard_stage(prior_dir, work / "test.npz", work / "splits.parquet",
                         work / "normalized", 0, 5, settings, seed=0, out=work / "kp.npz",
                         mesh_dir=work / "kp_meshes")
    with np.load(work / "kp.npz") as data:
        assert data["vertices"].shape == (5, template.n_vertices, 3)
        assert np.isfinite(data["vertices"]).all()


def test_shards_carry_the_seam_gaps_that_stitching_closes(tiny_prior, garment_case):
    """Each shard has per-frame seam gaps; registering without stitching leaves the
    wedges of the grid's seam apart, with it they meet."""
    prior_dir, _ = tiny_prior
    work, _ = garment_case
    gaps = {}
    for stitch in (True, False):
        settings = RegistrationSettings.from_dict({**SETTINGS, "stitch": stitch})
        out = work / f"stitch_{stitch}.npz"
        register_shard_stage(prior_dir, work / "test.npz", work / "splits.parquet",
                             work / "normalized", 0, 2, settings, seed=0, out=out,
                             mesh_dir=work / f"stitch_{stitch}_meshes",
                             coarse_path=work / "coarse.npz")
        with np.load(out) as data:
            gaps[stitch] = (data["seam_gap_mean_mm"], data["seam_gap_max_mm"])
    for mean, largest in gaps.values():
        assert mean.shape == largest.shape == (2,)
        assert (largest >= mean).all() and (mean >= 0).all()
    assert gaps[False][0].min() > 10 * max(gaps[True][0].max(), 1e-3)


def write_scan(path, points, normals=None):
    cloud = trimesh.PointCloud(points)
    if normals is not None:
        cloud.metadata["normals"] = normals
    cloud.export(path)


def test_register_a_users_scan(tiny_prior, tmp_path):
    prior_dir, template = tiny_prior
    shape = deforming_sequence(template, n_frames=1)[0]
    rotation = trimesh.transformations.rotation_matrix(0.3, [0, 0, 1])[:3, :3]
    world = apply_rigid(shape, rotation, np.array([500.0, -200.0, 1000.0]))
    write_scan(tmp_path / "scan.ply", world)  # no normals: they are estimated
    rc = main(["register", "--prior", str(prior_dir), "--scan", str(tmp_path / "scan.ply"),
               "--out", str(tmp_path / "mesh.ply"), "--settings", json.dumps(SETTINGS),
               "--keep-going"])  # the random prior's fit fails the fit rule
    assert rc == 0
    mesh = trimesh.load(tmp_path / "mesh.ply", process=False)
    assert mesh.vertices.shape == (template.n_vertices, 3)
    assert np.array_equal(mesh.faces, template.faces)
    # The result lives where the scan is (world coordinates), not in the normalised frame.
    assert np.linalg.norm(mesh.vertices.mean(0) - world.mean(0)) < 100.0


@pytest.mark.parametrize("case,words", [
    ("empty", "empty"), ("nan", "NaN"), ("metres", "millimetres"), ("few", "at least"),
    ("scaled_1e30", "10 km"), ("line", "on a line")])
def test_register_refuses_bad_scans(tiny_prior, tmp_path, capsys, case, words):
    prior_dir, template = tiny_prior
    points = deforming_sequence(template, n_frames=1)[0]
    if case == "empty":
        (tmp_path / "scan.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\n"
                                           "property float x\nproperty float y\n"
                                           "property float z\nend_header\n")
    else:
        if case == "nan":
            points = points.copy()
            points[3] = np.nan
        elif case == "metres":
            points = points / 1000.0
        elif case == "few":
            points = points[:50]
        elif case == "scaled_1e30":
            points = points * 1e30
        elif case == "line":
            points = np.outer(np.linspace(0.0, 500.0, 400), [1.0, 0.5, 0.2])
        write_scan(tmp_path / "scan.ply", points)
    rc = main(["register", "--prior", str(prior_dir), "--scan", str(tmp_path / "scan.ply"),
               "--out", str(tmp_path / "mesh.ply")])
    assert rc != 0
    assert words in capsys.readouterr().err
    assert not (tmp_path / "mesh.ply").exists()


def test_moved_scan_keeps_the_world():
    from scipy.spatial.transform import Rotation

    from clothreg.procrustes import kabsch
    from clothreg.registration.placement import AlignedScan

    rng = np.random.default_rng(0)
    mean = rng.normal(scale=100.0, size=(50, 3))
    world_rotation = Rotation.from_euler("xyz", [20, -10, 35], degrees=True).as_matrix()
    world_points = apply_rigid(mean, world_rotation, np.array([5.0, 300.0, -40.0]))
    normals = rng.normal(size=(50, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    # An alignment 6 degrees off: the registration (the mean itself here) lands tilted.
    guess_rotation = world_rotation @ Rotation.from_euler("z", 6, degrees=True).as_matrix()
    guess_translation = np.array([15.0, 310.0, -30.0])
    scan = AlignedScan((world_points - guess_translation) @ guess_rotation,
                       normals @ guess_rotation, guess_rotation, guess_translation)
    fixed = scan.moved(*kabsch(scan.points, mean))
    np.testing.assert_allclose(fixed.points, mean, atol=1e-9)
    np.testing.assert_allclose(fixed.to_world(fixed.points), world_points, atol=1e-9)
    np.testing.assert_allclose(fixed.rotation, world_rotation, atol=1e-12)
    np.testing.assert_allclose(fixed.normals @ fixed.rotation.T, normals, atol=1e-12)


def test_alignment_settles_where_the_registration_meets_the_mean():
    from scipy.spatial.transform import Rotation

    from clothreg.registration.placement import AlignedScan
    from clothreg.registration.user_scans import settle_alignment

    rng = np.random.default_rng(1)
    mean = rng.normal(scale=100.0, size=(80, 3))
    tilt = Rotation.from_euler("zx", [8, -5], degrees=True).as_matrix()
    scan = AlignedScan(mean @ tilt.T + 20.0, np.zeros_like(mean), np.eye(3), np.zeros(3))
    calls = []

    def register(s: AlignedScan) -> np.ndarray:  # follows the placement halfway, as SyNoRiM
        calls.append(1)
        return 0.5 * s.points + 0.5 * mean

    settled, targets = settle_alignment(scan, register(scan), register, mean, iterations=30)
    np.testing.assert_allclose(settled.points, mean, atol=1.0)
    assert np.abs(targets - mean).max() < 1.0
    assert len(calls) < 30  # stopped once settled
    np.testing.assert_allclose(settled.to_world(settled.points), scan.points, atol=1e-9)


def test_read_scan_keeps_a_seeded_subset_and_estimates_its_normals(tmp_path):
    import open3d as o3d

    from clothreg.registration.inputs import read_scan

    directions = np.random.default_rng(0).normal(size=(50_000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(300.0 * directions))
    o3d.io.write_point_cloud(str(tmp_path / "bare.ply"), cloud)
    points, normals = read_scan(tmp_path / "bare.ply", max_points=2000, seed=3)
    assert points.shape == normals.shape == (2000, 3)
    again, _ = read_scan(tmp_path / "bare.ply", max_points=2000, seed=3)
    np.testing.assert_array_equal(points, again)
    radial = np.abs((normals * points / np.linalg.norm(points, axis=1, keepdims=True)).sum(1))
    assert np.median(radial) > 0.99  # a sphere's normals, fitted on the subset
    cloud.normals = o3d.utility.Vector3dVector(directions)
    o3d.io.write_point_cloud(str(tmp_path / "with_normals.ply"), cloud)
    points, normals = read_scan(tmp_path / "with_normals.ply", max_points=2000, seed=3)
    np.testing.assert_allclose(normals, points / 300.0, atol=1e-5)  # the file's own normals


@pytest.mark.parametrize("suffix", [".obj", ".stl", ".ply"])
def test_a_mesh_scan_is_its_surface_sampled_evenly_with_its_faces_normals(tmp_path, suffix):
    """A scanner's mesh (OBJ, STL, a PLY with faces) is read as points spread over its
    surface, not refused as empty (open3d reads no points from OBJ and STL) nor read as its
    crowded vertices; a PLY point cloud stays its points (above)."""
    from clothreg.registration.inputs import read_scan

    # A sphere whose triangles crowd one cap: its vertices would oversample that cap.
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=300.0)
    crowded = sphere.subdivide(np.flatnonzero(sphere.triangles_center[:, 2] > 250.0))
    crowded.export(tmp_path / f"scan{suffix}")
    points, normals = read_scan(tmp_path / f"scan{suffix}", max_points=3000, seed=4)
    assert points.shape == normals.shape == (3000, 3)
    again, _ = read_scan(tmp_path / f"scan{suffix}", max_points=3000, seed=4)
    np.testing.assert_array_equal(points, again)
    radius = np.linalg.norm(points, axis=1)
    assert np.abs(radius - 300.0).max() < 15.0  # on the surface (its flat faces)
    outward = (normals * points / radius[:, None]).sum(1)
    assert np.median(outward) > 0.99  # the faces' normals, outward
    cap = (points[:, 2] > 250.0).mean()  # the cap's share of the area, about 8 %
    assert cap < 0.12 < (crowded.vertices[:, 2] > 250.0).mean()


def test_a_corrupt_mesh_scan_is_named(tmp_path):
    from clothreg.errors import InputError
    from clothreg.registration.inputs import read_scan

    (tmp_path / "scan.obj").write_text("v 1 2\nf 1 2 3 4 5\n")
    with pytest.raises(InputError, match=r"scan\.obj: cannot read the mesh"):
        read_scan(tmp_path / "scan.obj")


def test_samples_average_independent_guided_samples(tiny_prior, garment_case, monkeypatch):
    """``samples: 2`` is the vertex-wise mean of two single-sample runs, one from each
    seeded x_T (sample 0 is the single sample), so its E_v is at most their mean."""
    import clothreg.registration.pipeline as pipeline
    from clothreg.prior.model import load_prior

    prior = load_prior(tiny_prior[0], device="cpu").requires_grad_(False)
    _, truth = garment_case
    normals = np.stack([area_weighted_vertex_normals(v, tiny_prior[1].faces) for v in truth])
    targets = truth + np.random.default_rng(1).normal(scale=3.0, size=truth.shape)
    frames = np.arange(3)

    def register(samples: int) -> np.ndarray:
        settings = RegistrationSettings.from_dict({**SETTINGS, "samples": samples})
        return pipeline.register_frames(prior, frames, truth[:3], normals[:3], targets[:3],
                                        settings, seed=5, progress=False)[0]

    both = register(2)
    first = register(1)
    original = pipeline.frame_noise
    monkeypatch.setattr(pipeline, "frame_noise",
                        lambda shape, frames, seed, sample=0: original(shape, frames, seed,
                                                                       sample + 1))
    second = register(1)
    assert np.abs(first - second).max() > 1.0  # two different samples
    np.testing.assert_allclose(both, (first + second) / 2, atol=1e-3)

    def error(vertices):
        return np.linalg.norm(vertices - truth[:3], axis=-1).mean(1)

    assert (error(both) <= (error(first) + error(second)) / 2 + 1e-4).all()


def test_a_shard_records_the_settings_it_registered_with(tiny_prior, garment_case, tmp_path,
                                                         monkeypatch, logged_params):
    """`clothreg compare` shows the params that differ between two runs: a registration's
    run must hold its variant's settings, or a change of rho would not show."""
    prior_dir, _ = tiny_prior
    work, _ = garment_case
    monkeypatch.setenv("CLOTHREG_RESULTS", str(tmp_path / "results"))
    settings = {**SETTINGS, "rho": 0.45}
    assert main(["register-shard", "--prior", str(prior_dir), "--scans", str(work / "test.npz"),
                 "--splits", str(work / "splits.parquet"), "--normalized",
                 str(work / "normalized"), "--coarse", str(work / "coarse.npz"), "--shard", "0",
                 "--frames-per-job", "2", "--out", str(tmp_path / "shard.npz"), "--meshes",
                 str(tmp_path / "meshes"), "--settings", json.dumps(settings), "--seed", "4",
                 "--garment", "grid"]) == 0
    params = logged_params()["register/ours/grid"]
    assert params["rho"] == "0.45" and params["tau"] == "3" and params["seed"] == "4"
    assert params["final_repeats"] == "1" and params["shard"] == "0"
    assert params["huber_p2p_mm"] == str(RegistrationSettings().huber_p2p_mm)
