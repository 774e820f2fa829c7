"""Coarse registration: functional-map solver, SyNoRiM training, baselines, stages."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import deforming_sequence, grid_template

from clothreg.coarse import simple
from clothreg.coarse.backbone import EdgeConv, NeighbourMax, dilated_knn_graphs, neighbour_max
from clothreg.coarse.fmap import (
    basis_flow,
    huber_weights,
    mutual_nearest,
    robust_fmap,
    solve_fmap,
)
from clothreg.errors import ConfigError, InputError
from clothreg.procrustes import rigid_icp


def _random_map(m: int, rng: np.random.Generator) -> torch.Tensor:
    q, _ = np.linalg.qr(rng.normal(size=(m, m)))
    return torch.tensor(q * rng.uniform(0.5, 2.0, size=m), dtype=torch.float64)


def test_fmap_solver_recovers_known_map_despite_outliers():
    rng = np.random.default_rng(0)
    m, n = 12, 400
    c_true = _random_map(m, rng)
    phi_s = torch.tensor(rng.normal(size=(n, m)))
    phi_t = phi_s @ c_true + 1e-3 * torch.tensor(rng.normal(size=(n, m)))
    outliers = rng.choice(n, size=n // 5, replace=False)
    phi_t[outliers] = torch.tensor(rng.normal(scale=3.0, size=(len(outliers), m)))
    c_plain = solve_fmap(phi_s, phi_t, ridge=0.0)
    c_robust, weights = robust_fmap(phi_s, phi_t, iterations=10, huber_k=1.5, ridge=0.0)
    err_plain = float(torch.linalg.norm(c_plain - c_true) / torch.linalg.norm(c_true))
    err_robust = float(torch.linalg.norm(c_robust - c_true) / torch.linalg.norm(c_true))
    assert err_robust < 0.05
    assert err_robust < 0.5 * err_plain
    # Outliers end with small weights, inliers with full ones.
    inlier = np.setdiff1d(np.arange(n), outliers)
    assert float(weights[outliers].mean()) < 0.5 * float(weights[inlier].mean())


def test_fmap_exact_without_noise_and_huber_weights():
    rng = np.random.default_rng(1)
    c_true = _random_map(6, rng)
    phi_s = torch.tensor(rng.normal(size=(50, 6)))
    c = solve_fmap(phi_s, phi_s @ c_true, ridge=0.0)
    assert torch.allclose(c, c_true, atol=1e-8)
    w = huber_weights(torch.tensor([0.5, 1.0, 4.0]), 1.0)
    assert torch.allclose(w, torch.tensor([1.0, 1.0, 0.25]))


def test_mutual_nearest_and_basis_flow():
    rng = np.random.default_rng(2)
    desc = torch.nn.functional.normalize(torch.tensor(rng.normal(size=(30, 8))), dim=1)
    perm = torch.tensor(rng.permutation(30))
    src, tgt = mutual_nearest(desc, desc[perm])
    assert len(src) == 30
    assert torch.equal(perm[tgt], src)
    # Bases related by the known permutation and map: the basis flow moves every source
    # point onto the target position of its counterpart when positions lie in the span.
    c_true = _random_map(8, rng)
    phi_s = torch.tensor(rng.normal(size=(30, 8)))
    phi_s[:, 0] = 1.0  # constants in the span, so centring keeps positions in it
    phi_t = (phi_s @ c_true)[perm]
    source = torch.tensor(rng.normal(size=(30, 3)))
    moved = phi_s @ torch.tensor(rng.normal(size=(8, 3)))
    # Target point j is source point perm[j] moved: phi_t[j] = phi_s[perm[j]] C.
    flow = basis_flow(phi_s, phi_t, c_true, source, moved[perm])
    assert torch.allclose(flow, moved - source, atol=1e-2)  # ridge bias only


def _sample_scan(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int):
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    points, face = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return points.astype(np.float32), mesh.face_normals[face].astype(np.float32)


def test_neighbour_max_matches_autograd_max_in_value_and_gradient():
    rng = np.random.default_rng(0)
    values = torch.tensor(rng.normal(size=(40, 5)), requires_grad=True)
    knn = torch.from_numpy(rng.integers(0, 40, size=(40, 6)))
    weights = torch.tensor(rng.normal(size=(40, 5)))
    ours = NeighbourMax.apply(values, knn)
    (grad_ours,) = torch.autograd.grad((ours * weights).sum(), values)
    reference = values[knn].max(dim=1).values
    (grad_reference,) = torch.autograd.grad((reference * weights).sum(), values)
    torch.testing.assert_close(ours, reference, rtol=0, atol=0)
    torch.testing.assert_close(grad_ours, grad_reference)
    assert torch.autograd.gradcheck(lambda v: NeighbourMax.apply(v, knn), (values,))
    with torch.no_grad():  # the gradient-free path
        torch.testing.assert_close(neighbour_max(values, knn), reference, rtol=0, atol=0)


def test_edgeconv_is_the_max_over_its_edge_features():
    torch.manual_seed(0)
    conv = EdgeConv(9, 16, relative_only=3)
    x = torch.randn(30, 9)
    knn = dilated_knn_graphs(x[:, :3], k=5, layers=1, dilation=1)[0]
    a = conv.center(x * conv.center_mask)
    b = conv.neighbor(x)
    edges = (a - b)[:, None, :] + b[knn]  # A x_i + B (x_j - x_i), [N, k, C]
    expected = torch.nn.functional.leaky_relu(conv.norm(edges.max(dim=1).values), 0.2)
    torch.testing.assert_close(conv(x, knn), expected)


def test_dilated_graphs_are_each_layers_own_neighbours():
    from scipy.spatial import cKDTree

    xyz = np.random.default_rng(1).normal(size=(200, 3))
    graphs = dilated_knn_graphs(torch.from_numpy(xyz), k=4, layers=3, dilation=2).numpy()
    tree = cKDTree(xyz)
    for layer, graph in enumerate(graphs):
        count = 4 * 2 ** layer
        _, nearest = tree.query(xyz, k=count + 1)
        np.testing.assert_array_equal(graph, nearest[:, 1:][:, ::count // 4][:, :4])
    assert (graphs != np.arange(200)[None, :, None]).all()  # never a point itself


@pytest.fixture
def tiny_problem():
    template = grid_template(n=14, seam=False)
    frames = deforming_sequence(template, n_frames=8, seed=0)
    scans = [_sample_scan(f, template.faces, 300, seed=i) for i, f in enumerate(frames)]
    return template, frames, scans


def _training_data(template, frames, scans, idx):
    from clothreg.coarse.train import TrainingData

    return TrainingData(mean=template.vertices, faces=template.faces,
                        gt=frames[idx].astype(np.float32), points=[scans[i][0] for i in idx],
                        normals=[scans[i][1] for i in idx], frames=np.asarray(idx))


def _tiny_config(mean):
    from clothreg.coarse.settings import SynorimConfig
    from clothreg.coarse.train import default_frame

    center, scale = default_frame(mean)
    return SynorimConfig(n_basis=8, descriptor_dim=8, width=16, layers=2, k=8,
                         source_points=120, target_points=200, center=center, scale=scale)


def test_training_loss_falls_on_a_tiny_set(tiny_problem, tmp_path):
    from clothreg.coarse.settings import TrainSettings
    from clothreg.coarse.train import train

    template, frames, scans = tiny_problem
    data = _training_data(template, frames, scans, list(range(6)))
    settings = TrainSettings(descriptor_steps=40, basis_steps=60, lr=3e-3, seed=0,
                             checkpoint_every=1000)
    _, history = train(data, _tiny_config(template.vertices), settings,
                           checkpoint=tmp_path / "state.pt", progress=False)
    desc = [h["loss"] for h in history if h["stage"] == 0]
    flow = [h["epe_final_mm"] for h in history if h["stage"] == 1]
    assert len(desc) == 40 and len(flow) == 60
    assert np.mean(desc[-10:]) < 0.8 * np.mean(desc[:10])
    assert np.mean(flow[-15:]) < 0.7 * np.mean(flow[:10])
    assert (tmp_path / "state.pt").is_file()


def test_scan_with_too_few_points_is_refused(tiny_problem):
    from clothreg.coarse.infer import SynorimRegistrar
    from clothreg.coarse.synorim import Synorim

    template, _, scans = tiny_problem
    mean = template.vertices
    registrar = SynorimRegistrar(Synorim(_tiny_config(mean)), mean, template.faces)
    points, normals = scans[0]
    targets = registrar(points, normals)
    assert targets.shape == mean.shape and np.isfinite(targets).all()
    with pytest.raises(InputError, match=r"99 points.*at least 100"):
        registrar(points[:99], normals[:99], where="scan of frame 7")


def test_later_iterations_start_from_the_previous_targets(tiny_problem):
    from clothreg.coarse.infer import SynorimRegistrar
    from clothreg.coarse.synorim import Synorim

    template, _, scans = tiny_problem
    torch.manual_seed(0)
    model = Synorim(_tiny_config(template.vertices))
    points, normals = scans[3]
    first = SynorimRegistrar(model, template.vertices, template.faces, passes=2)(points, normals)
    twice = SynorimRegistrar(model, template.vertices, template.faces, passes=2,
                             iterations=2)(points, normals)
    # The second iteration is a registration whose template is the first one's result.
    again = SynorimRegistrar(model, first.astype(np.float64), template.faces,
                             passes=2)(points, normals)
    # (up to the float32 rounding of ``first``, which the networks amplify a little)
    moved = np.abs(twice - first).max()
    assert moved > 1e-3 and np.abs(twice - again).max() < 0.05 * moved


def test_passes_on_two_workers_give_the_targets_of_one_thread(tiny_problem):
    from clothreg.coarse.infer import SynorimRegistrar
    from clothreg.coarse.synorim import Synorim

    template, _, scans = tiny_problem
    torch.manual_seed(0)
    model = Synorim(_tiny_config(template.vertices))
    points, normals = scans[2]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        alone = SynorimRegistrar(model, template.vertices, template.faces, passes=3,
                                 iterations=2, workers=1)(points, normals)
    finally:
        torch.set_num_threads(threads)
    two = SynorimRegistrar(model, template.vertices, template.faces, passes=3, iterations=2,
                           workers=2)
    # bit for bit, pass by pass in order, and torch's thread count left as it was
    np.testing.assert_array_equal(two(points, normals), alone)
    assert torch.get_num_threads() == threads
    assert not np.array_equal(two(points, normals), two(*scans[5]))


def test_map_on_threads_keeps_order_grad_mode_and_thread_count():
    from clothreg.device import map_on_threads

    threads = torch.get_num_threads()
    seen = []

    def probe(item: int) -> tuple[int, bool, int]:
        seen.append(item)
        return item * item, torch.is_grad_enabled(), torch.get_num_threads()

    items = list(range(9))
    with torch.no_grad():
        results = map_on_threads(probe, items, workers=3)
    assert [r[0] for r in results] == [i * i for i in items] and sorted(seen) == items
    # each worker on one torch thread, under the caller's (thread-local) grad mode
    assert all(not grad and count == 1 for _, grad, count in results)
    assert torch.get_num_threads() == threads
    assert map_on_threads(probe, items, workers=1) == [(i * i, True, threads) for i in items]


def test_bootstrapped_pairs_keep_the_ground_truth(tiny_problem):
    from clothreg.coarse.synorim import Synorim
    from clothreg.coarse.train import bootstrapped, sample_pair

    template, frames, scans = tiny_problem
    data = _training_data(template, frames, scans, list(range(6)))
    torch.manual_seed(0)
    model = Synorim(_tiny_config(template.vertices))
    pair = sample_pair(data, 2, model.config, np.random.default_rng(0))
    registered = data.gt[2][pair.source_index]
    config = model.config
    for _ in range(2):  # a restart of a restarted pair too
        pair = bootstrapped(model, pair, data)
        start = pair.source.xyz.numpy() * config.scale + np.asarray(config.center)
        # Restarted anywhere, the source plus its flow is still the registered frame.
        np.testing.assert_allclose(start + pair.gt_flow.numpy() * config.scale, registered,
                                   atol=1e-3 * config.scale)
        assert np.abs(start - template.vertices[pair.source_index]).max() > 1e-3


def test_icp_baseline_recovers_a_rigid_motion_and_snaps(tiny_problem):
    from scipy.spatial.transform import Rotation

    template, _, _ = tiny_problem
    mean = template.vertices
    rot = Rotation.from_euler("xyz", [1.5, -1.0, 2.0], degrees=True).as_matrix()
    moved = mean @ rot.T + np.array([3.0, -2.0, 2.0])
    r, t = rigid_icp(mean, moved, iterations=50, trim=1.0, tol_mm=1e-9)
    assert np.abs(mean @ r.T + t - moved).max() < 1e-3
    snapped = simple.icp_snap_targets(mean, moved.astype(np.float32), iterations=50, trim=1.0)
    assert np.abs(snapped - moved).max() < 1e-3
    assert np.array_equal(simple.mean_shape_targets(mean), mean.astype(np.float32))


def _write_problem(root, template, frames, scans):
    from clothreg.atomic import save_npz
    from clothreg.dataset import GarmentData, write_garment

    n = len(frames)
    table = pd.DataFrame({"frame": np.arange(n), "clip": 0, "subject": "s",
                          "source": "synthetic"})
    write_garment(root / "normalized", GarmentData(template, frames.astype(np.float32), table))
    split = ["train"] * (n - 2) + ["interpolation", "extrapolation"]
    pd.DataFrame({"frame": np.arange(n), "clip": 0, "subject": "s",
                  "split": split}).to_parquet(root / "splits.parquet")
    for name, idx in (("train", range(n - 2)), ("test", range(n - 2, n))):
        save_npz(root / f"{name}.npz", frames=np.asarray(list(idx)),
                 points=np.stack([scans[i][0] for i in idx]),
                 normals=np.stack([scans[i][1] for i in idx]))


def test_stages_train_infer_evaluate(tiny_problem, tmp_path, monkeypatch, logged_params):
    from clothreg.cli import main
    from clothreg.coarse.stage import evaluate_coarse, summarize
    from clothreg.device import resolve_device

    monkeypatch.setenv("CLOTHREG_RESULTS", str(tmp_path))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    template, frames, scans = tiny_problem
    _write_problem(tmp_path, template, frames, scans)
    common = ["--normalized", str(tmp_path / "normalized")]
    assert main(["train-synorim", *common, "--splits", str(tmp_path / "splits.parquet"),
                 "--scans", str(tmp_path / "train.npz"), "--out", str(tmp_path / "model"),
                 "--settings", json.dumps({"n_basis": 8, "descriptor_dim": 8, "width": 8,
                                           "layers": 1, "source_points": 100,
                                           "target_points": 150, "descriptor_steps": 3,
                                           "basis_steps": 3, "device": "cpu"}),
                 "--threads", "1", "--no-progress"]) == 0
    assert (tmp_path / "model" / "model.safetensors").is_file()
    tables = {}
    for method in ("synorim", "mean", "icp"):
        out = tmp_path / f"{method}.npz"
        assert main(["infer-coarse", "--method", method, *common, "--scans",
                     str(tmp_path / "test.npz"), "--model", str(tmp_path / "model"),
                     "--out", str(out), "--settings", '{"device": "auto"}', "--threads", "1",
                     "--no-progress"]) == 0
        with np.load(out) as npz:
            assert npz["targets"].shape == (2, template.n_vertices, 3)
            assert list(npz["frames"]) == [6, 7] and (npz["seconds"] > 0).all()
        tables[method] = evaluate_coarse(out, tmp_path / "normalized",
                                         tmp_path / "splits.parquet")
    summary = summarize(tables)
    assert set(summary["split"]) == {"interpolation", "extrapolation"}
    # Each MLflow run records the settings its job read: training not the test-time keys,
    # inference its method's (SyNoRiM all of them, ICP its two, the mean shape none).
    params = logged_params()
    assert params["train_synorim"]["descriptor_steps"] == "3"
    assert "test_passes" not in params["train_synorim"]
    assert {"test_passes", "icp_trim"} <= set(params["infer_coarse_synorim/synorim"])
    # The device each ran on, not the configured "auto".
    assert params["train_synorim"]["device"] == "cpu"
    assert params["infer_coarse_synorim/synorim"]["device"] == str(resolve_device("auto"))
    assert set(params["infer_coarse_icp/icp"]) == {"method", "scans", "seed", "threads",
                                                  "icp_iterations", "icp_trim"}
    assert set(params["infer_coarse_mean/mean"]) == {"method", "scans", "seed", "threads"}
    gt = frames[6]
    expected = float(np.linalg.norm(template.vertices - gt, axis=1).mean())
    mean_row = tables["mean"].set_index("frame").loc[6, "E_v"]
    assert mean_row == pytest.approx(expected, rel=1e-5)


def test_training_refuses_test_frames_and_small_scans(tiny_problem, tmp_path, capsys):
    from clothreg.atomic import save_npz
    from clothreg.cli import main

    template, frames, scans = tiny_problem
    _write_problem(tmp_path, template, frames, scans)
    args = ["train-synorim", "--normalized", str(tmp_path / "normalized"), "--splits",
            str(tmp_path / "splits.parquet"), "--out", str(tmp_path / "model"),
            "--settings", '{"descriptor_steps": 1, "basis_steps": 1}', "--no-progress"]
    assert main([*args, "--scans", str(tmp_path / "test.npz")]) == 1
    assert "not training frames" in capsys.readouterr().err
    save_npz(tmp_path / "small.npz", frames=np.array([0]), points=scans[0][0][None, :50],
             normals=scans[0][1][None, :50])
    assert main([*args, "--scans", str(tmp_path / "small.npz")]) == 1
    err = capsys.readouterr().err
    assert "frame 0" in err and "50 points" in err and "at least 100" in err
    assert not (tmp_path / "model" / "model.safetensors").exists()


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
def test_training_and_registration_run_on_the_device(tiny_problem, device):
    from clothreg.coarse.infer import SynorimRegistrar
    from clothreg.coarse.settings import TrainSettings
    from clothreg.coarse.train import train

    template, frames, scans = tiny_problem
    data = _training_data(template, frames, scans, list(range(4)))
    settings = TrainSettings(descriptor_steps=3, basis_steps=4, bootstrap_prob=1.0, seed=2)
    model, history = train(data, _tiny_config(template.vertices), settings, progress=False,
                           device=device)
    assert {p.device.type for p in model.parameters()} == {device}
    assert len(history) == 7 and np.isfinite([h["loss"] for h in history]).all()
    targets = SynorimRegistrar(model, template.vertices, template.faces, passes=2,
                               iterations=2)(*scans[7])
    # Not compared with the CPU's weights: the grid's neighbours tie exactly, and ties
    # order differently on the two devices (tests/test_neighbours.py compares the search).
    assert targets.shape == template.vertices.shape and np.isfinite(targets).all()


def test_killed_training_resumes_to_the_same_weights(tiny_problem, tmp_path):
    from clothreg.coarse.settings import TrainSettings
    from clothreg.coarse.train import train

    template, frames, scans = tiny_problem
    data = _training_data(template, frames, scans, list(range(4)))
    config = _tiny_config(template.vertices)
    settings = TrainSettings(descriptor_steps=4, basis_steps=6, checkpoint_every=3, seed=1)
    reference, _ = train(data, config, settings, progress=False)

    def crash(step: int, record: dict) -> None:
        if step == 9:
            raise KeyboardInterrupt

    state = tmp_path / "state.pt"
    with pytest.raises(KeyboardInterrupt):
        train(data, config, settings, checkpoint=state, callback=crash, progress=False)
    resumed, history = train(data, config, settings, checkpoint=state, progress=False)
    assert len(history) < 10  # it did resume, not restart
    for name, tensor in reference.state_dict().items():
        diff = float((tensor - resumed.state_dict()[name]).abs().max())
        assert diff < 1e-4, (name, diff)  # float rounding only


def test_articulation_moves_frame_and_scan_together():
    from scipy.spatial import cKDTree

    from clothreg.coarse.augment import articulate

    rng = np.random.default_rng(3)
    mean = rng.uniform(-100, 100, size=(300, 3))
    registered = mean + rng.normal(scale=5.0, size=mean.shape)
    points, normals = registered[:120].copy(), np.tile([0.0, 0.0, 1.0], (120, 1))
    moved, moved_points, moved_normals = articulate(mean, registered, points, normals,
                                                    bends=2, max_deg=60.0, softness=20.0,
                                                    rng=rng)
    # a scan point on a registered vertex follows that vertex: ground truth stays exact
    assert np.allclose(moved_points, moved[:120], atol=1e-6)
    assert np.allclose(np.linalg.norm(moved_normals, axis=1), 1.0)
    assert np.linalg.norm(moved - registered, axis=1).max() > 1.0
    # off the vertices the scan stays on the bent surface (no tearing)
    between = 0.5 * (registered[:60] + registered[60:120])
    _, bent_between, _ = articulate(mean, registered, between, normals[:60], 1, 60.0, 20.0,
                                    np.random.default_rng(4))
    bent_frame, _, _ = articulate(mean, registered, points, normals, 1, 60.0, 20.0,
                                  np.random.default_rng(4))
    before = cKDTree(registered).query(between)[0].mean()
    after = cKDTree(bent_frame).query(bent_between)[0].mean()
    assert after < 1.5 * before + 1.0


def test_articulation_by_zero_degrees_is_the_identity():
    from clothreg.coarse.augment import articulate

    rng = np.random.default_rng(0)
    mean = rng.normal(size=(50, 3))
    points, normals = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    moved, moved_points, moved_normals = articulate(mean, mean, points, normals, 3, 0.0,
                                                    1.0, rng)
    assert np.allclose(moved, mean) and np.allclose(moved_points, points)
    assert np.allclose(moved_normals, normals)


def test_synorim_block_splits_into_its_parts_and_back():
    from clothreg.coarse.settings import BLOCK_KEYS, SynorimSettings

    block = {"width": 16, "descriptor_steps": 7, "test_passes": 2, "threads": 3}
    settings = SynorimSettings.from_dict(block)
    assert (settings.model.width, settings.train.descriptor_steps) == (16, 7)
    assert (settings.infer.test_passes, settings.threads) == (2, 3)
    assert set(settings.to_dict()) == set(BLOCK_KEYS)
    assert SynorimSettings.from_dict(settings.to_dict()) == settings
    with pytest.raises(ConfigError, match=r"synorim\.test_passes: 0 must be >= 1"):
        SynorimSettings.from_dict({"test_passes": 0})
    with pytest.raises(ConfigError, match="unknown keys"):
        SynorimSettings.from_dict({"temperature_init": 0.1})  # not a key of the block


def test_synorim_config_refuses_unknown_keys():
    from clothreg.coarse.settings import SynorimConfig

    config = SynorimConfig(width=16)
    assert SynorimConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ConfigError, match="widht"):
        SynorimConfig.from_dict({**config.to_dict(), "widht": 16})
