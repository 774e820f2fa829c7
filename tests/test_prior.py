"""Diffusion prior: schedule/DDIM against diffusers, masked loss, determinism, resume after
SIGKILL, stitched sampling, quality measures, and the CLI stages on tiny data."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch
from conftest import REPO, deforming_sequence, grid_template

from clothreg.errors import ConfigError, InputError
from clothreg.prior.quality import (
    edge_length_distortion,
    nearest_frame_distance,
    seam_gaps,
    seam_gaps_from_reads,
    unique_edges,
)
from clothreg.prior.schedule import (
    alphas_cumprod,
    ddim_step,
    ddim_timesteps,
    make_noise_scheduler,
    predict_eps,
    predict_x0,
)
from clothreg.prior.settings import PriorSettings
from clothreg.prior.train import learning_rate, masked_mse, train

TINY = {"block_out_channels": [8, 16], "norm_num_groups": 4, "steps": 24, "batch_size": 4,
        "lr": 2e-3, "lr_warmup": 2, "checkpoint_every": 6, "log_every": 4, "sample_steps": 8,
        "grid_samples": 2, "quality_samples": 2}


@pytest.fixture
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def tiny_garment(tmp_path_factory):
    """A seamed grid garment: template, layout at 16 px, 12 training maps (files too)."""
    from clothreg.atomic import save_npy
    from clothreg.uv.layout import UVLayout

    folder = tmp_path_factory.mktemp("prior_data")
    template = grid_template(10)
    frames = deforming_sequence(template, 12, seed=3)
    mean_template = template.with_vertices(frames.mean(axis=0))
    layout = UVLayout.from_template(mean_template, 16, refine_iterations=30)
    layout.fit_scale(frames)
    maps = layout.to_map(torch.as_tensor(frames, dtype=torch.float32)).numpy()
    layout.save(folder / "layout.safetensors")
    save_npy(folder / "maps.npy", maps)
    template.to_obj(folder / "template.obj")
    return {"folder": folder, "template": template, "layout": layout, "maps": maps,
            "frames": frames}


# ----------------------------------------------------------------------------- schedule


def test_schedule_is_the_papers_linear_beta():
    alphas = alphas_cumprod()
    betas = 1 - alphas / torch.cat([torch.ones(1), alphas[:-1]])
    assert len(alphas) == 1000
    assert betas[0].item() == pytest.approx(1e-4, rel=1e-3)
    assert betas[-1].item() == pytest.approx(0.02, rel=1e-3)
    assert torch.all(betas[1:] > betas[:-1])


def test_ddim_timesteps_match_diffusers():
    from diffusers import DDIMScheduler

    scheduler = DDIMScheduler(num_train_timesteps=1000, beta_start=1e-4, beta_end=0.02,
                              beta_schedule="linear", clip_sample=False)
    scheduler.set_timesteps(50)
    assert ddim_timesteps(1000, 50) == scheduler.timesteps.tolist()
    assert ddim_timesteps(1000, 50)[:2] == [980, 960] and ddim_timesteps(1000, 50)[-1] == 0


@pytest.mark.parametrize("eta", [0.0, 0.7])
def test_ddim_step_matches_diffusers(eta):
    from diffusers import DDIMScheduler

    scheduler = DDIMScheduler(num_train_timesteps=1000, beta_start=1e-4, beta_end=0.02,
                              beta_schedule="linear", clip_sample=False)
    scheduler.set_timesteps(50)
    alphas = alphas_cumprod()
    g = torch.Generator().manual_seed(0)
    for t in (980, 500, 20, 0):
        x = torch.randn(2, 3, 8, 8, generator=g)
        eps = torch.randn(2, 3, 8, 8, generator=g)
        noise = torch.randn(2, 3, 8, 8, generator=g)
        expected = scheduler.step(eps, t, x, eta=eta, variance_noise=noise).prev_sample
        prev = alphas[t - 20] if t - 20 >= 0 else torch.tensor(1.0)
        ours = ddim_step(x, eps, alphas[t], prev, eta=eta, noise=noise)
        torch.testing.assert_close(ours, expected, rtol=1e-4, atol=1e-5)


def test_predict_x0_and_eps_invert_the_forward_process():
    scheduler = make_noise_scheduler()
    g = torch.Generator().manual_seed(1)
    x0 = torch.randn(4, 3, 8, 8, generator=g)
    eps = torch.randn(4, 3, 8, 8, generator=g)
    t = torch.tensor([0, 10, 500, 999])
    x_t = scheduler.add_noise(x0, eps, t)
    a = alphas_cumprod()[t].view(-1, 1, 1, 1)
    torch.testing.assert_close(predict_x0(x_t, eps, a), x0, rtol=1e-3, atol=2e-3)
    torch.testing.assert_close(predict_eps(x_t, x0, a), eps, rtol=1e-3, atol=1e-3)


def test_ddim_step_with_true_noise_recovers_clean_signal():
    # With the exact ε, a deterministic DDIM step lands on the forward process at t_prev.
    g = torch.Generator().manual_seed(2)
    alphas = alphas_cumprod()
    x0 = torch.randn(1, 3, 4, 4, generator=g)
    eps = torch.randn(1, 3, 4, 4, generator=g)
    x_t = alphas[600].sqrt() * x0 + (1 - alphas[600]).sqrt() * eps
    x_prev = ddim_step(x_t, eps, alphas[600], alphas[580])
    torch.testing.assert_close(x_prev, alphas[580].sqrt() * x0 + (1 - alphas[580]).sqrt() * eps)


# ----------------------------------------------------------------------------- training


def test_masked_mse_ignores_pixels_outside_the_mask():
    mask = torch.zeros(4, 4)
    mask[1:3, 1:3] = 1
    target = torch.zeros(2, 3, 4, 4)
    pred = torch.zeros(2, 3, 4, 4)
    pred[..., 0, 0] = 100.0  # outside
    assert masked_mse(pred, target, mask).item() == 0.0
    pred[..., 1, 1] = 2.0  # inside: 1 of 4 valid pixels at error 4
    assert masked_mse(pred, target, mask).item() == pytest.approx(1.0)


def test_learning_rate_warms_up_and_decays():
    s = PriorSettings.from_dict({"lr": 1.0, "lr_warmup": 10, "steps": 110, "lr_min_ratio": 0.1})
    assert learning_rate(0, s) == pytest.approx(0.1)
    assert learning_rate(9, s) == pytest.approx(1.0)
    assert learning_rate(110, s) == pytest.approx(0.1)
    assert learning_rate(60, s) == pytest.approx(0.55)


def test_settings_refuse_unknown_and_inconsistent_keys():
    with pytest.raises(ConfigError, match="unknown"):
        PriorSettings.from_dict({"stepz": 3})
    with pytest.raises(ConfigError, match="divisible"):
        PriorSettings.from_dict({"block_out_channels": [12, 16], "norm_num_groups": 8})
    with pytest.raises(ConfigError, match="prediction"):
        PriorSettings.from_dict({"prediction": "velocity"})


def test_training_is_deterministic_and_learns(tiny_garment, one_thread):
    mask = tiny_garment["layout"].mask
    settings = PriorSettings.from_dict({**TINY, "steps": 60})
    a = train(tiny_garment["maps"], mask, settings, seed=0, progress=False)
    b = train(tiny_garment["maps"], mask, settings, seed=0, progress=False)
    c = train(tiny_garment["maps"], mask, settings, seed=1, progress=False)
    assert a.losses == b.losses
    assert a.losses != c.losses
    assert np.mean(a.losses[-15:]) < 0.8 * np.mean(a.losses[:5])


def test_x0_prediction_trains_and_converts_to_eps(tiny_garment, one_thread):
    from clothreg.prior.model import DiffusionPrior

    settings = PriorSettings.from_dict({**TINY, "prediction": "sample", "steps": 4})
    result = train(tiny_garment["maps"], tiny_garment["layout"].mask, settings, seed=0,
                   progress=False)
    prior = DiffusionPrior(result.unet, tiny_garment["layout"], settings).eval()
    x_t = torch.randn(2, 3, 16, 16)
    with torch.no_grad():
        x0 = prior.x0(x_t, 300)
        eps = prior.eps(x_t, 300)
    torch.testing.assert_close(predict_x0(x_t, eps, prior.alpha_bar(300)), x0,
                               rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("recipe", [{"prediction": "v_prediction"},
                                    {"prediction": "epsilon", "loss_weighting": "min_snr"},
                                    {"prediction": "v_prediction", "loss_weighting": "min_snr"},
                                    {"prediction": "epsilon", "cpu_bf16": True},
                                    {"prediction": "epsilon", "loss_weighting": "min_snr",
                                     "patch_size": 2}])
def test_other_recipes_learn_to_denoise_and_sample(tiny_garment, one_thread, recipe):
    """Trained, the network's x̂0 at a mid noise level is much closer to the data than an
    untrained network's (a test that fails when the training loop does nothing), and the
    model samples finite maps."""
    from clothreg.prior.model import DiffusionPrior
    from clothreg.prior.sample import ddim_sample

    settings = PriorSettings.from_dict({**TINY, **recipe, "steps": 150, "lr": 3e-3})
    layout = tiny_garment["layout"]
    maps = torch.as_tensor(tiny_garment["maps"])
    scheduler = make_noise_scheduler(prediction=settings.prediction)
    noise = torch.randn(maps.shape, generator=torch.Generator().manual_seed(5))
    t = 300
    x_t = scheduler.add_noise(maps, noise, torch.full((len(maps),), t))

    def x0_error(steps: int) -> float:
        result = train(tiny_garment["maps"], layout.mask, PriorSettings.from_dict(
            {**settings.to_dict(), "steps": steps}), seed=0, progress=False)
        prior = DiffusionPrior(result.ema_unet(settings, 16), layout, settings).eval()
        with torch.no_grad():
            return float(masked_mse(prior.x0(x_t, t), maps, layout.mask)), prior

    untrained, _ = x0_error(1)
    trained, prior = x0_error(settings.steps)
    assert trained < 0.5 * untrained
    assert torch.isfinite(ddim_sample(prior, 2, seed=0)).all()


def test_a_patched_prior_maps_full_maps_and_loads_from_its_folder(tiny_garment, tmp_path,
                                                                 one_thread):
    """patch_size 2: the U-Net runs at half the resolution on 12 channels, the prior still
    maps [B, 3, R, R] maps to maps, and its model folder loads to the same network."""
    from clothreg.prior.model import DiffusionPrior, load_prior, save_prior, unet_kwargs

    settings = PriorSettings.from_dict({**TINY, "patch_size": 2, "steps": 3})
    result = train(tiny_garment["maps"], tiny_garment["layout"].mask, settings, seed=0,
                   progress=False)
    assert unet_kwargs(settings, 16) == {**unet_kwargs(PriorSettings.from_dict(TINY), 16),
                                              "sample_size": 8, "in_channels": 12,
                                              "out_channels": 12}
    unet = result.ema_unet(settings, 16)
    save_prior(tmp_path / "prior", unet, settings, 16, result.fingerprint)
    tiny_garment["layout"].save(tmp_path / "prior" / "layout.safetensors")
    loaded = load_prior(tmp_path / "prior")
    prior = DiffusionPrior(unet, tiny_garment["layout"], settings).eval()
    x_t = torch.randn(2, *prior.map_shape)
    with torch.no_grad():
        eps = prior.eps(x_t, 500)
        torch.testing.assert_close(loaded.eps(x_t, 500), eps)
    assert eps.shape == x_t.shape == (2, 3, 16, 16)
    # the output at a pixel depends on the input around it (the shuffles are aligned)
    row, col = torch.nonzero(prior.mask)[int(prior.mask.sum()) // 2].tolist()
    x = x_t.clone().requires_grad_(True)
    prior.eps(x, 500)[0, :, row, col].sum().backward()
    assert x.grad[0, :, row - 1:row + 2, col - 1:col + 2].abs().sum() > 0
    with pytest.raises(ConfigError, match="patch size 3"):
        unet_kwargs(PriorSettings.from_dict({**TINY, "patch_size": 3}), 16)


def test_velocity_conversion_inverts_the_forward_process():
    from clothreg.prior.schedule import eps_x0_from_velocity

    scheduler = make_noise_scheduler(prediction="v_prediction")
    g = torch.Generator().manual_seed(2)
    x0, eps = torch.randn(3, 3, 4, 4, generator=g), torch.randn(3, 3, 4, 4, generator=g)
    t = torch.tensor([5, 400, 990])
    x_t = scheduler.add_noise(x0, eps, t)
    v = scheduler.get_velocity(x0, eps, t)
    got_eps, got_x0 = eps_x0_from_velocity(x_t, v, alphas_cumprod()[t].view(-1, 1, 1, 1))
    torch.testing.assert_close(got_eps, eps, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(got_x0, x0, rtol=1e-4, atol=1e-4)


def test_min_snr_weights_clip_the_x0_weight_at_gamma():
    from clothreg.prior.schedule import snr_loss_weight

    alphas = alphas_cumprod()[torch.tensor([0, 500, 999])]
    snr = alphas / (1 - alphas)
    x0_weight = snr_loss_weight(alphas, "sample", 5.0)
    torch.testing.assert_close(x0_weight, torch.clamp(snr, max=5.0))
    # ε and v losses are the x0 loss scaled by SNR and SNR + 1: the same effective weight.
    torch.testing.assert_close(snr_loss_weight(alphas, "epsilon", 5.0) * snr, x0_weight)
    torch.testing.assert_close(snr_loss_weight(alphas, "v_prediction", 5.0) * (snr + 1),
                               x0_weight)


CHILD = textwrap.dedent("""
    import sys, time, json
    import numpy as np, torch
    from clothreg.prior.settings import PriorSettings
    from clothreg.prior.train import train
    torch.set_num_threads(1)
    maps = np.load(sys.argv[1]); mask = torch.from_numpy(np.load(sys.argv[2]))
    settings = PriorSettings.from_dict(json.loads(sys.argv[4]))
    delay = float(sys.argv[5])
    result = train(maps, mask, settings, seed=0, checkpoint=sys.argv[3], progress=False,
                   on_log=lambda step, losses: time.sleep(delay))
    np.save(sys.argv[6], np.array(result.losses))
    print(json.dumps({"step": result.step, "resumed_from": result.resumed_from}))
""")


def test_training_killed_with_sigkill_resumes_from_its_checkpoint(tiny_garment, tmp_path,
                                                                 one_thread):
    maps_path, mask_path = tmp_path / "maps.npy", tmp_path / "mask.npy"
    np.save(maps_path, tiny_garment["maps"])
    np.save(mask_path, tiny_garment["layout"].mask.numpy())
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    checkpoint = tmp_path / "ckpt" / "last.pt"
    settings = {**TINY, "steps": 40, "checkpoint_every": 5, "log_every": 1}
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    args = [sys.executable, str(script), str(maps_path), str(mask_path), str(checkpoint),
            json.dumps(settings)]

    child = subprocess.Popen([*args, "0.15", str(tmp_path / "a.npy")], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not checkpoint.is_file() and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.4)  # a few steps past the first checkpoint
    assert child.poll() is None, "training finished before it could be killed"
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    assert child.returncode == -signal.SIGKILL
    killed_at = int(torch.load(checkpoint, weights_only=True)["step"])
    assert 0 < killed_at < 40

    done = subprocess.run([*args, "0", str(tmp_path / "b.npy")], env=env, capture_output=True,
                          text=True, check=True)
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report == {"step": 40, "resumed_from": killed_at}
    assert "resuming prior training from step" in done.stderr

    resumed = np.load(tmp_path / "b.npy")
    reference = train(tiny_garment["maps"], tiny_garment["layout"].mask,
                      PriorSettings.from_dict(settings), seed=0, progress=False).losses
    assert len(resumed) == len(reference) == 40
    np.testing.assert_allclose(resumed, reference, rtol=1e-4, atol=1e-6)


def test_checkpoint_of_other_settings_is_not_resumed(tiny_garment, tmp_path, one_thread):
    checkpoint = tmp_path / "last.pt"
    mask = tiny_garment["layout"].mask
    train(tiny_garment["maps"], mask, PriorSettings.from_dict({**TINY, "steps": 6}), seed=0,
          checkpoint=checkpoint, progress=False)
    other = train(tiny_garment["maps"], mask,
                  PriorSettings.from_dict({**TINY, "steps": 6, "lr": 1e-4}), seed=0,
                  checkpoint=checkpoint, progress=False)
    assert other.resumed_from is None
    same = train(tiny_garment["maps"], mask, PriorSettings.from_dict({**TINY, "steps": 8}),
                 seed=0, checkpoint=checkpoint, progress=False)
    assert same.resumed_from is None  # steps change the lr schedule: a new run


def test_checkpoint_loads_with_weights_only(tiny_garment, tmp_path, one_thread):
    checkpoint = tmp_path / "last.pt"
    train(tiny_garment["maps"], tiny_garment["layout"].mask,
          PriorSettings.from_dict({**TINY, "steps": 3}), seed=0, checkpoint=checkpoint,
          progress=False)
    state = torch.load(checkpoint, weights_only=True)
    assert state["step"] == 3 and len(state["losses"]) == 3


# ----------------------------------------------------------------------------- sampling


def test_seam_gaps_from_wedge_reads():
    # vertex 0: one wedge; vertex 1: wedges 1, 2; vertex 2: wedges 3, 4, 5
    wedge_vertex = np.array([0, 1, 1, 2, 2, 2])
    reads = np.zeros((2, 6, 3))
    reads[0, 2] = [3.0, 4.0, 0.0]
    reads[1, 5] = [0.0, 0.0, 2.0]
    reads[1, 4] = [0.0, 0.0, -1.0]
    np.testing.assert_allclose(seam_gaps_from_reads(reads, wedge_vertex),
                               [[5.0, 0.0], [0.0, 3.0]])


def _untrained_prior(tiny_garment):
    from clothreg.prior.model import DiffusionPrior, build_unet

    settings = PriorSettings.from_dict(TINY)
    torch.manual_seed(0)
    return DiffusionPrior(build_unet(settings, 16), tiny_garment["layout"], settings).eval()


def test_sampling_is_deterministic_for_a_seed(tiny_garment, one_thread):
    from clothreg.prior.sample import ddim_sample

    prior = _untrained_prior(tiny_garment)
    a = ddim_sample(prior, 3, seed=5)
    torch.testing.assert_close(a, ddim_sample(prior, 3, seed=5))
    assert not torch.allclose(a, ddim_sample(prior, 3, seed=6))
    assert torch.all(a[:, :, ~tiny_garment["layout"].mask] == 0)
    assert torch.isfinite(a).all()


def test_bf16_precision_keeps_fp32_outputs_and_the_weights(tiny_garment, one_thread):
    from clothreg.prior.model import native_bf16

    prior = _untrained_prior(tiny_garment)
    bf16 = prior.with_precision("bf16")
    assert bf16.autocast == native_bf16(torch.device("cpu"))
    assert not prior.autocast and bf16.unet is prior.unet  # a view, not a copy of the weights
    x = torch.randn(2, prior.unet.config.in_channels, 16, 16, requires_grad=True)
    eps = bf16.eps(x, 500)
    assert eps.dtype == torch.float32
    (grad,) = torch.autograd.grad(eps.square().sum(), x)
    assert grad.dtype == torch.float32 and torch.isfinite(grad).all()
    reference = prior.eps(x, 500)
    if bf16.autocast:  # bf16 keeps 8 bits of mantissa: close, not equal
        assert not torch.equal(eps, reference)
    torch.testing.assert_close(eps, reference, atol=0.1, rtol=0.05)
    with pytest.raises(InputError, match="fp16"):
        prior.with_precision("fp16")


def test_sampler_stitches_after_every_step_and_closes_seams(tiny_garment, one_thread):
    """An oracle denoiser of one target map whose right UV island is offset (a seam
    split): without stitching DDIM reproduces the split, with stitching it is closed."""
    from clothreg.prior.model import DiffusionPrior
    from clothreg.prior.sample import ddim_sample

    layout = tiny_garment["layout"]
    mask = layout.mask
    target = torch.from_numpy(tiny_garment["maps"][:1]).clone()
    right = torch.zeros(16, 16, dtype=torch.bool)
    right[:, 8:] = True
    target[:, :, right & mask] += 0.5

    class Oracle(DiffusionPrior):
        calls = 0

        def network(self, x_t, t):
            a = self.alpha_bar(t)
            return (x_t - a.sqrt() * target) / (1 - a).sqrt()

    class CountingLayout:
        def __init__(self, inner):
            self.inner, self.stitches = inner, 0

        def to(self, device):
            return self

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def stitch(self, maps):
            self.stitches += 1
            return self.inner.stitch(maps)

    settings = PriorSettings.from_dict(TINY)
    oracle = Oracle(torch.nn.Identity(), CountingLayout(layout), settings)
    loose = ddim_sample(oracle, 1, seed=0, stitch=False)
    assert oracle.layout.stitches == 0
    torch.testing.assert_close(loose, target * mask, rtol=1e-4, atol=1e-4)
    stitched = ddim_sample(oracle, 1, seed=0)
    assert oracle.layout.stitches == settings.sample_steps
    torch.testing.assert_close(stitched, layout.stitch(target), rtol=1e-4, atol=1e-4)

    gap_loose = seam_gaps(loose, layout).mean()
    gap_stitched = seam_gaps(stitched, layout).mean()
    assert gap_loose > 0.3 * layout.scale_mm.min()
    assert gap_stitched < 0.2 * gap_loose


def test_quality_measures():
    template = grid_template(6)
    edges = unique_edges(template.faces)
    v = template.vertices
    assert len(edges) == 3 * 25 + 2 * 5  # quads' 3 edges each + the last row/column
    np.testing.assert_allclose(edge_length_distortion(v[None], v, edges), 0.0, atol=1e-12)
    np.testing.assert_allclose(edge_length_distortion(1.1 * v[None], v, edges), 0.1)
    frames = np.stack([v + i for i in range(7)])
    samples = np.stack([frames[4] + 0.2, frames[1]])
    dist, index = nearest_frame_distance(samples, [frames[:3], frames[3:]])
    assert index.tolist() == [4, 1]
    np.testing.assert_allclose(dist, [0.2 * np.sqrt(3), 0.0], atol=1e-5)


# ----------------------------------------------------------------------------- CLI stages


def test_cli_train_sample_and_quality(tiny_garment, tmp_path, monkeypatch, logged_params):
    import trimesh

    from clothreg.cli import main
    from clothreg.prior.model import load_prior

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    data, out = tiny_garment["folder"], tmp_path / "prior"
    rc = main(["train-prior", "--layout", str(data / "layout.safetensors"), "--maps",
               str(data / "maps.npy"), "--out", str(out), "--settings", json.dumps(TINY),
               "--threads", "1", "--garment", "grid"])
    assert rc == 0
    for name in ("model.safetensors", "config.json", "layout.safetensors", "samples.png",
                 "loss.png", "losses.parquet", "checkpoints/last.pt"):
        assert (out / name).is_file(), name
    config = json.loads((out / "config.json").read_text())
    assert config["training"]["steps"] == TINY["steps"]
    # Its MLflow run records what the training read, not prior-quality's sample count.
    params = logged_params()["train_prior/grid"]
    assert params["steps"] == str(TINY["steps"]) and "quality_samples" not in params
    prior = load_prior(out)
    assert prior.timesteps(8)[0] == 875 and prior.resolution == 16

    assert main(["sample", "--prior", str(out), "-n", "2", "--out", str(tmp_path / "s"),
                 "--threads", "1"]) == 0
    mesh = trimesh.load(tmp_path / "s" / "sample_001.ply", process=False)
    assert len(mesh.vertices) == tiny_garment["template"].n_vertices
    assert (tmp_path / "s" / "grid.png").stat().st_size > 1000
    # Its own folder is replaced on a rerun; the prior's folder and a user's are refused.
    assert main(["sample", "--prior", str(out), "-n", "1", "--out", str(tmp_path / "s")]) == 0
    assert sorted(p.name for p in (tmp_path / "s").glob("*.ply")) == ["sample_000.ply"]
    before = sorted(p.name for p in out.iterdir())
    assert main(["sample", "--prior", str(out), "-n", "1", "--out", str(out)]) == 1
    assert sorted(p.name for p in out.iterdir()) == before
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "sample_000.ply").write_text("my mesh")
    assert main(["sample", "--prior", str(out), "-n", "1", "--out", str(mine)]) == 1
    assert (mine / "sample_000.ply").read_text() == "my mesh"

    assert main(["prior-quality", "--prior", str(out), "--maps", str(data / "maps.npy"),
                 "--template", str(data / "template.obj"), "--out", str(tmp_path / "q"),
                 "-n", "2", "--threads", "1"]) == 0
    summary = json.loads((tmp_path / "q" / "quality.json").read_text())
    assert summary["seam_gap_mean_mm"] < summary["seam_gap_mean_mm_unstitched"]
    assert summary["train_edge_distortion_median"] < 0.05
    import pandas as pd

    table = pd.read_parquet(tmp_path / "q" / "quality.parquet")
    assert len(table) == 4 and set(table.stitched) == {True, False}


def test_cli_rejects_bad_inputs(tiny_garment, tmp_path, capsys):
    from clothreg.cli import main

    data = tiny_garment["folder"]
    np.save(tmp_path / "bad.npy", np.zeros((3, 3, 8, 8), np.float32))
    rc = main(["train-prior", "--layout", str(data / "layout.safetensors"), "--maps",
               str(tmp_path / "bad.npy"), "--out", str(tmp_path / "p"),
               "--settings", json.dumps(TINY)])
    assert rc == 1
    assert "expected [N, 3, 16, 16]" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()
    rc = main(["train-prior", "--layout", str(data / "layout.safetensors"), "--maps",
               str(data / "maps.npy"), "--out", str(tmp_path / "p"), "--settings", '{"x": 1}'])
    assert rc == 1
    rc = main(["sample", "--prior", str(tmp_path / "nothing"), "--out", str(tmp_path / "s")])
    assert rc == 1


@pytest.mark.shared
def test_seam_gap_on_the_real_tshirt(real_tshirt):
    """Real seams (2-3 wedges per vertex): a stitched map has far smaller seam gaps than
    the same map unstitched."""
    from clothreg.template import Template
    from clothreg.uv.layout import UVLayout

    template = Template.from_obj(real_tshirt / "template.obj")
    layout = UVLayout.from_template(template, 64)
    maps = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    loose = seam_gaps(maps * layout.mask, layout)
    stitched = seam_gaps(layout.stitch(maps), layout)
    assert loose.shape == (2, len(template.seam_vertices)) == (2, 373)
    assert stitched.mean() < 0.5 * loose.mean()
