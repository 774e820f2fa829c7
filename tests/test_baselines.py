"""Baselines of Table 2: refinements, PCA, compositional VAE, 3D-CODED and their stages."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
import trimesh
from conftest import deforming_sequence, grid_template

from clothreg.baselines.refine import REFINEMENTS, Refiner, uniform_laplacian
from clothreg.baselines.settings import BaselinesSettings, RefineSettings
from clothreg.metrics import area_weighted_vertex_normals, frame_metrics
from clothreg.neighbours import FixedPoints


def _smoothed(vertices: np.ndarray, faces: np.ndarray, rounds: int = 20) -> np.ndarray:
    lap = uniform_laplacian(len(vertices), faces)
    degree = np.asarray(lap.diagonal())[:, None]
    out = vertices.copy()
    for _ in range(rounds):
        out = out - 0.5 * (lap @ out) / degree
    return out


@pytest.fixture(scope="module")
def toy_case():
    """A wavy sheet (ground truth), its scan, and an over-smoothed, shifted start."""
    template = grid_template(16, seam=False)
    truth = template.vertices.copy()
    truth[:, 2] += 6.0 * np.sin(truth[:, 0] / 25.0) * np.cos(truth[:, 1] / 30.0)
    mesh = trimesh.Trimesh(truth, template.faces, process=False)
    points, face = trimesh.sample.sample_surface(mesh, 1500, seed=0)
    normals = mesh.face_normals[face]
    start = _smoothed(truth, template.faces) + np.array([0.0, 0.0, 2.0])
    return template, truth, points, normals, start


@pytest.mark.parametrize("method", REFINEMENTS)
def test_refinement_energy_falls_and_fits_the_scan(toy_case, method):
    template, truth, points, normals, start = toy_case
    refiner = Refiner(method, template.faces, template.vertices, RefineSettings())
    result, energies = refiner.refine(start, points, normals)
    assert result.shape == truth.shape and np.isfinite(result).all()
    assert len(energies) == 201
    assert energies[-1] < 0.5 * energies[0]
    before = frame_metrics(start, truth, template.faces)
    after = frame_metrics(result, truth, template.faces)
    assert after["E_pt"] < before["E_pt"]
    assert after["E_v"] < before["E_v"]


WEIGHT_KEY = {"lap_reg": "uncovered_lap", "lap_precond": "uncovered_precond",
              "arap": "uncovered_arap"}


@pytest.fixture(scope="module")
def stray_case(toy_case):
    """The wavy sheet's scan, and a start on the sheet whose last column hangs 30 mm
    below it: the scan points above that column are nearer the next one (20 mm away), so
    none picks it, and Eq. 7 alone gives it no pull."""
    template, truth, points, normals, _ = toy_case
    stray = template.vertices[:, 0] > np.quantile(template.vertices[:, 0], 0.9)
    start = truth + np.array([0.0, 0.0, 2.0])
    start[stray, 2] -= 30.0
    return template, truth, points, normals, start, stray


@pytest.mark.parametrize("method", REFINEMENTS)
def test_uncovered_weight_adds_the_unpicked_vertices_plane_term(stray_case, method):
    from clothreg.registration.guidance import huber, uncovered_plane_offsets

    template, _, points, normals, start, stray = stray_case
    unit = RefineSettings().unit_mm
    v = torch.as_tensor(start / unit, dtype=torch.float32)
    y = torch.as_tensor(points / unit, dtype=torch.float32)
    n = torch.as_tensor(normals, dtype=torch.float32)
    energies, terms = [], []
    for weight in (0.0, 3.0):
        refiner = Refiner(method, template.faces, template.vertices,
                          RefineSettings(**{WEIGHT_KEY[method]: weight}))
        state = {"scan": FixedPoints(y[None])} if weight else {}
        refiner.update(v, y, state)
        energies.append(refiner.energy(v, v, y, n, state, 2.0 / unit))
        if weight:
            offsets = uncovered_plane_offsets(v[None], y[None], n[None], state["nearest"][None],
                                              state["nearest_point"])
            assert bool((offsets[0, torch.as_tensor(stray)] != 0).any())
            terms.append(weight * huber(offsets, 2.0 / unit).sum())
    assert terms[0] > 0 and torch.allclose(energies[1] - energies[0], terms[0])


@pytest.mark.parametrize("method", ["lap_reg", "lap_precond"])
def test_uncovered_weight_brings_back_a_column_no_scan_point_picks(stray_case, method):
    # (ARAP's rigidity alone brings this column back, so the toy cannot show the term there.)
    template, truth, points, normals, start, stray = stray_case
    gap = {}
    for weight in (0.0, 10.0):
        refiner = Refiner(method, template.faces, template.vertices,
                          RefineSettings(**{WEIGHT_KEY[method]: weight}))
        result, _ = refiner.refine(start, points, normals)
        gap[weight] = np.abs(result[stray, 2] - truth[stray, 2]).mean()
    assert gap[10.0] < 0.9 * gap[0.0]


def test_precond_matrix_is_largesteps_formula():
    from clothreg.baselines.refine import precond_matrix

    template = grid_template(5, seam=False)
    matrix = precond_matrix(template.n_vertices, template.faces, 10.0).toarray()
    # I + λ(D − A): rows sum to 1, symmetric, diagonal 1 + λ·degree.
    np.testing.assert_allclose(matrix.sum(axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(matrix, matrix.T)
    assert matrix[0, 0] == pytest.approx(1.0 + 10.0 * 3)  # a corner with 3 neighbours


def test_pca_keeps_the_variance_and_fits_targets():
    from clothreg.baselines.pca import fit_pca

    template = grid_template(8, seam=False)
    frames = deforming_sequence(template, n_frames=12, seed=1)
    rng = np.random.default_rng(0)
    frames = frames + rng.normal(scale=0.5, size=frames.shape)
    prior = fit_pca(frames, template.vertices, variance=0.95)
    assert prior.explained_variance_ratio.sum() >= 0.95
    fewer = fit_pca(frames, template.vertices, variance=0.5)
    assert fewer.n_components <= prior.n_components
    # A full basis reproduces a training frame from its dense targets.
    full = fit_pca(frames, template.vertices, variance=1.0)
    dense = full.decode(full.fit_targets(frames[3:4]))[0]
    np.testing.assert_allclose(dense, frames[3], atol=1e-2)
    # From keypoints, the least-squares fit is at least as good as the mean at them.
    idx = np.sort(rng.choice(template.n_vertices, 30, replace=False))
    fit = prior.decode(prior.fit_targets(frames[3:4, idx], idx))[0]
    mean_error = np.linalg.norm(prior.decode(np.zeros((1, prior.n_components)))[0][idx]
                                - frames[3, idx], axis=1).mean()
    assert np.linalg.norm(fit[idx] - frames[3, idx], axis=1).mean() < mean_error


def _falls(losses: list[float], window: int = 10) -> bool:
    return float(np.mean(losses[-window:])) < 0.7 * float(np.mean(losses[:window]))


def test_vae_trains_with_a_falling_loss_and_fits_a_scan():
    from clothreg.baselines.settings import VAESettings
    from clothreg.baselines.train import train_loop
    from clothreg.baselines.vae import build_vae, fit_codes, make_vae_loss
    from clothreg.uv.layout import UVLayout

    template = grid_template(10)
    frames = deforming_sequence(template, n_frames=8)
    layout = UVLayout.from_template(template, 16)
    layout.fit_scale(frames)
    maps = layout.to_map(torch.as_tensor(frames, dtype=torch.float32)).numpy()
    settings = VAESettings(channels=(8, 16), latent_channels=(4,), groups=4, batch_size=4,
                           fit_iterations=20, keypoint_iterations=10, scan_points=0)
    torch.manual_seed(0)
    model = build_vae(settings, 16)
    losses, _ = train_loop(model, make_vae_loss(model, maps, layout.mask, settings), 80, 5e-3,
                           0, "k", progress=False)
    assert _falls(losses)
    normals = area_weighted_vertex_normals(frames[2], template.faces)
    verts, energies = fit_codes(model, layout, model.zero_codes(1), frames[2], normals,
                                settings, keypoints=(np.arange(0, 100, 7), frames[2][::7]))
    assert verts.shape == (template.n_vertices, 3) and np.isfinite(verts).all()
    assert len(energies) == 30


def test_3dcoded_trains_with_a_falling_loss_and_chamfer_opt_helps():
    from clothreg.baselines.coded import build_coded, chamfer, make_coded_loss, predict
    from clothreg.baselines.settings import CodedSettings
    from clothreg.baselines.train import train_loop

    template = grid_template(10, seam=False)
    frames = deforming_sequence(template, n_frames=8).astype(np.float32)
    settings = CodedSettings(latent=32, encoder_width=16, decoder_width=64, input_points=64,
                             batch_size=4, opt_iterations=30, opt_lr=1e-2, opt_points=100)
    torch.manual_seed(0)
    model = build_coded(settings, template.vertices)
    losses, _ = train_loop(model, make_coded_loss(model, frames, frames, settings), 150, 2e-3,
                           0, "k", progress=False)
    assert _falls(losses)
    plain, _ = predict(model, frames[1], settings, optimise=False)
    opt, energies = predict(model, frames[1], settings, optimise=True)
    assert plain.shape == opt.shape == (template.n_vertices, 3)
    scan = torch.as_tensor(frames[1]) / model.scale_mm
    assert chamfer(torch.as_tensor(opt) / model.scale_mm, scan) \
        <= chamfer(torch.as_tensor(plain) / model.scale_mm, scan)
    assert energies[-1] < energies[0]


TINY = BaselinesSettings.from_dict({
    "threads": 1,
    "device": "cpu",
    "refine": {"iterations": 20},
    "pca": {"variance": 0.95},
    "vae": {"channels": [8, 16], "latent_channels": [4], "groups": 4, "steps": 6,
            "batch_size": 2, "checkpoint_every": 3, "fit_iterations": 4,
            "keypoint_iterations": 2},
    "coded": {"latent": 16, "encoder_width": 8, "decoder_width": 32, "input_points": 32,
              "steps": 6, "batch_size": 2, "checkpoint_every": 3, "opt_iterations": 3,
              "opt_points": 50},
})


@pytest.fixture(scope="module")
def garment_folders(tmp_path_factory):
    from clothreg.dataset import GarmentData, write_garment
    from clothreg.scans import ScanSet, save_scans
    from clothreg.uv.layout import UVLayout

    work = tmp_path_factory.mktemp("baselines")
    template = grid_template(10)
    truth = deforming_sequence(template, n_frames=8).astype(np.float32)
    frames = pd.DataFrame({"frame": range(8), "clip": "c", "subject": "s",
                           "source": [f"{i}" for i in range(8)]})
    write_garment(work / "normalized", GarmentData(template, truth, frames))
    split = ["train"] * 5 + ["interpolation", "extrapolation", "interpolation"]
    frames.assign(split=split).to_parquet(work / "splits.parquet")
    normals = np.stack([area_weighted_vertex_normals(v, template.faces) for v in truth])
    scans = ScanSet(np.arange(8), truth, normals.astype(np.float32))
    test = [5, 6, 7]
    save_scans(work / "test.npz", ScanSet(scans.frames[test], truth[test], scans.normals[test]))
    save_scans(work / "train.npz", ScanSet(scans.frames[:5], truth[:5], scans.normals[:5]))
    rng = np.random.default_rng(0)
    np.savez(work / "coarse.npz", frames=np.array(test),
             targets=(truth[test] + rng.normal(scale=2.0, size=truth[test].shape)))
    layout = UVLayout.from_template(template, 16)
    layout.fit_scale(truth[:5])
    (work / "uv").mkdir()
    layout.save(work / "uv" / "layout.safetensors")
    np.save(work / "uv" / "maps.npy", layout.to_map(torch.as_tensor(truth[:5])).numpy())
    return work, truth


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
def test_stages_train_and_run_every_method(garment_folders, tmp_path, monkeypatch, device,
                                           logged_params):
    from clothreg.baselines.stage import run_baseline_stage, train_baseline_stage
    from clothreg.evaluation import load_result

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    work, truth = garment_folders
    models = tmp_path / "models"
    settings = TINY.replace(device=device)
    for model in ("pca", "vae", "3dcoded"):
        summary = train_baseline_stage(model, work / "normalized", work / "splits.parquet",
                                       models / model, settings, seed=0, uv_dir=work / "uv",
                                       scans_path=work / "train.npz", progress=False)
        assert (models / model / "model.safetensors").is_file()
        if model != "pca":
            assert (models / model / "checkpoints" / "last.pt").is_file()
            assert summary["steps"] == 6
    methods = {"lap_reg": None, "lap_precond": None, "arap": None, "pca": "pca",
               "pca_kp20": "pca", "vae": "vae", "vae_kp20": "vae", "3dcoded": "3dcoded",
               "3dcoded_opt": "3dcoded"}
    for method, model in methods.items():
        out = tmp_path / "baselines" / method / "g" / "test.npz"
        run_baseline_stage(method, work / "normalized", work / "test.npz", out, settings,
                           seed=0, coarse_path=work / "coarse.npz",
                           model_dir=models / model if model else None, progress=False)
        frames, vertices, seconds = load_result(out)
        assert frames.tolist() == [5, 6, 7]
        assert vertices.shape == (3, truth.shape[1], 3) and np.isfinite(vertices).all()
        assert (seconds >= 0).all()
    # Each run's MLflow params hold its own sub-block of `baselines` and where it ran.
    params = logged_params()
    refined, vae = params["baseline/lap_reg"], params["baseline/vae_kp20"]
    assert refined["device"] == device and "refine.iterations" in refined
    assert not [name for name in refined if name.startswith(("vae.", "pca.", "coded."))]
    assert "vae.steps" in vae and not [name for name in vae if name.startswith("refine.")]


def test_resume_continues_from_the_checkpoint(tmp_path):
    """A run killed after a checkpoint resumes and ends where an uninterrupted one does."""
    from clothreg.baselines.train import train_loop

    def make():
        torch.manual_seed(0)
        return torch.nn.Linear(4, 1)

    data = torch.randn(32, 4, generator=torch.Generator().manual_seed(1))

    def loss_of(model, stop_at=None):
        calls = [0]

        def loss_fn(generator):
            calls[0] += 1
            if stop_at is not None and calls[0] > stop_at:
                raise RuntimeError("killed")  # as a job killed mid-run
            batch = data[torch.randint(0, 32, (8,), generator=generator)]
            return (model(batch) - batch.sum(1, keepdim=True)).pow(2).mean()
        return loss_fn

    whole = make()
    losses_whole, _ = train_loop(whole, loss_of(whole), 10, 1e-2, 0, "k", progress=False)
    ckpt = tmp_path / "last.pt"
    killed = make()
    with pytest.raises(RuntimeError, match="killed"):
        train_loop(killed, loss_of(killed, stop_at=7), 10, 1e-2, 0, "k", checkpoint=ckpt,
                   checkpoint_every=5, progress=False)
    resumed = make()
    losses, start = train_loop(resumed, loss_of(resumed), 10, 1e-2, 0, "k", checkpoint=ckpt,
                               checkpoint_every=5, progress=False)
    assert start == 5
    np.testing.assert_allclose(losses, losses_whole, rtol=1e-6)
    for a, b in zip(whole.parameters(), resumed.parameters(), strict=True):
        torch.testing.assert_close(a, b)
    # Another fingerprint (settings or data changed): training starts again from step 0.
    _, start = train_loop(make(), loss_of(make()), 10, 1e-2, 0, "other", checkpoint=ckpt,
                          progress=False)
    assert start is None


def test_unknown_method_is_a_config_error(tmp_path):
    from clothreg.baselines.stage import run_baseline_stage
    from clothreg.errors import ConfigError

    with pytest.raises(ConfigError, match=r"unknown baseline method 'nope'; known: .*vae_kp<N>"):
        run_baseline_stage("nope", tmp_path, tmp_path / "test.npz", tmp_path / "out.npz",
                           BaselinesSettings())
