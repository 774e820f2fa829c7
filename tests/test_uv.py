"""UV displacement maps: Φ, Ψ, stitching, normalisation, persistence and the bake stage."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import REPO, deforming_sequence, grid_template

from clothreg.errors import InputError
from clothreg.uv.layout import UVLayout
from clothreg.uv.raster import wedge_charts
from clothreg.uv.settings import UVSettings
from clothreg.uv.stage import bake_garment


def _real_aligned(real_tshirt):
    import trimesh

    from clothreg.procrustes import apply_rigid, kabsch
    from clothreg.template import Template

    template = Template.from_obj(real_tshirt / "template.obj")
    frame = np.asarray(trimesh.load(real_tshirt / "frame_4046.ply", process=False).vertices,
                       dtype=np.float64)
    rotation, translation = kabsch(frame, template.vertices)
    return template, apply_rigid(frame, rotation, translation)


def _round_trip(layout: UVLayout, vertices: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        back = layout.to_vertices(layout.to_map(torch.from_numpy(vertices)[None]))[0]
    return np.linalg.norm(back.numpy() - vertices, axis=1)


def _seam_spread(layout: UVLayout, maps: torch.Tensor) -> float:
    """Largest difference between the values the wedges of one vertex read."""
    reads = layout.read_wedges(maps).detach().numpy()  # [B, W, C]
    wv = layout.wedge_vertex
    hi = np.full((reads.shape[0], layout.n_vertices, reads.shape[2]), -np.inf)
    lo = np.full_like(hi, np.inf)
    np.maximum.at(hi, (slice(None), wv), reads)
    np.minimum.at(lo, (slice(None), wv), reads)
    seam = np.flatnonzero(np.bincount(wv, minlength=layout.n_vertices) > 1)
    assert len(seam) > 0
    return float((hi - lo)[:, seam].max())


# --------------------------------------------------------------------------- real T-shirt


@pytest.fixture(scope="module")
def real_frame(real_tshirt):
    template, aligned = _real_aligned(real_tshirt)
    rms = np.sqrt(((aligned - template.vertices) ** 2).sum(1).mean())
    assert 40.0 < rms < 90.0  # the "about 60 mm"
    return template, aligned


@pytest.mark.parametrize(("resolution", "mean_max", "p99_max"),
                         [(256, 0.1, 1.0), (128, 0.25, None)])
def test_round_trip_real_tshirt_plain_bake(real_frame, resolution, mean_max, p99_max):
    template, aligned = real_frame
    layout = UVLayout.from_template(template, resolution, refine="none")
    error = _round_trip(layout, aligned)
    assert error.mean() < mean_max
    if p99_max is not None:
        assert np.percentile(error, 99) < p99_max
    # Ψ must really read the map: a zero map gives back the mean shape, far from the frame.
    zero = layout.to_vertices(torch.zeros(1, 3, resolution, resolution))[0].numpy()
    assert np.abs(zero - template.vertices).max() < 1e-3
    assert np.linalg.norm(zero - aligned, axis=1).mean() > 20.0


def test_exact_bake_real_tshirt_r256_seams_and_idempotence(real_frame):
    template, aligned = real_frame
    layout = UVLayout.from_template(template, 256, refine="auto")
    assert layout.settings["refine_applied"] == "exact"
    layout.fit_scale(aligned[None])
    error = _round_trip(layout, aligned)
    assert error.mean() < 1e-3 and error.max() < 0.05
    maps = layout.to_map(torch.from_numpy(aligned)[None])
    stitched = layout.stitch(maps)
    # 1e-5 of the displacement scale: map values are in units of the scale.
    assert _seam_spread(layout, stitched) < 1e-5
    assert (layout.stitch(stitched) - stitched).abs().max() < 1e-5
    # The plain bake does not have this property (the test can fail).
    plain = UVLayout.from_template(template, 256, refine="none")
    plain.fit_scale(aligned[None])
    assert _seam_spread(plain, plain.stitch(plain.to_map(torch.from_numpy(aligned)[None]))) > 1e-3


# --------------------------------------------------------------------------- tiny template


@pytest.fixture(scope="module")
def small_exact():
    template = grid_template(6)
    return template, UVLayout.from_template(template, 64, refine="exact")


def test_mask_and_coverage(tiny_template):
    layout = UVLayout.from_template(tiny_template, 64)
    r = layout.resolution
    uv = tiny_template.uvs[tiny_template.face_wedges]
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    covered = layout.coverage_flat.sum()
    assert abs(covered - area * r * r) < 0.05 * area * r * r
    assert (layout.mask_flat >= layout.coverage_flat).all()
    assert layout.mask_flat.sum() > covered  # the dilated ring exists
    assert layout.mask.shape == (r, r) and layout.mask.dtype == torch.bool
    # The two islands are separate charts; nothing is baked far from them.
    assert len(np.unique(wedge_charts(tiny_template.face_wedges, tiny_template.n_wedges))) == 2
    assert not layout.mask_flat.reshape(r, r)[:, -1].any()
    # Every wedge reads only baked pixels; both operators are partitions of unity.
    assert layout.mask_flat[layout.sample.indices].all()
    np.testing.assert_allclose(np.asarray(layout.psi.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    rows = np.asarray(layout.phi.sum(axis=1)).ravel()
    np.testing.assert_allclose(rows[layout.mask_flat], 1.0, atol=1e-12)
    assert np.all(rows[~layout.mask_flat] == 0)


def test_linear_fields_round_trip_exactly_away_from_borders(tiny_template):
    """Barycentric bake + bilinear read reproduce a field linear in UV inside a chart."""
    layout = UVLayout.from_template(tiny_template, 128, refine="none")
    uv_of_vertex = np.zeros((tiny_template.n_vertices, 2))
    uv_of_vertex[tiny_template.wedge_vertex] = tiny_template.uvs
    n = math.isqrt(tiny_template.n_vertices)
    row, col = np.divmod(np.arange(tiny_template.n_vertices), n)
    interior = ((row > 0) & (row < n - 1) & (col > 0) & (col < n - 1)
                & (np.abs(col - (n - 1) / 2) > 2))  # away from the (diagonal) seam
    field = np.stack([uv_of_vertex[:, 0] * 50, uv_of_vertex[:, 1] * -30,
                      np.full(len(uv_of_vertex), 7.0)], axis=1)
    error = _round_trip(layout, tiny_template.vertices + field)
    assert interior.sum() > 10 and error[interior].max() < 1e-6
    assert error.max() < 1.0


def test_exact_bake_seams_idempotence_noise(small_exact):
    template, layout = small_exact
    assert layout.settings["refine_applied"] == "exact"
    torch.manual_seed(0)
    noise = torch.randn(4, 3, 64, 64, dtype=torch.float64) * layout.mask
    stitched = layout.stitch(noise)
    assert _seam_spread(layout, noise) > 0.1  # raw noise disagrees across the seam
    assert _seam_spread(layout, stitched) < 1e-5
    assert (layout.stitch(stitched) - stitched).abs().max() < 1e-5 * stitched.abs().max()
    frames = deforming_sequence(template, 3)
    assert _round_trip(layout, frames[1]).max() < 1e-4


def test_to_map_masks_and_scales(small_exact):
    template, layout = small_exact
    frames = deforming_sequence(template, 5)
    layout = UVLayout.from_template(template, 32)
    scale = layout.fit_scale(frames)
    expected = np.sqrt(((frames - template.vertices) ** 2).mean(axis=(0, 1)))
    np.testing.assert_allclose(scale, np.maximum(expected, 0.01 * expected.max()))
    maps = layout.to_map(frames.astype(np.float32))
    assert maps.shape == (5, 3, 32, 32) and maps.dtype == torch.float32
    assert (maps[:, :, ~layout.mask] == 0).all()
    assert maps[:, :, layout.mask].std() > 0.3  # roughly unit variance after scaling
    single = layout.to_map(frames[0])
    torch.testing.assert_close(single[0], layout.to_map(frames[:1])[0])
    back = layout.to_vertices(maps)
    assert back.shape == (5, template.n_vertices, 3)


def test_gradients_match_finite_differences():
    template = grid_template(4)
    layout = UVLayout.from_template(template, 12, refine="exact")
    layout.fit_scale(deforming_sequence(template, 3))
    torch.manual_seed(0)
    vertices = (torch.from_numpy(template.vertices)[None]
                + torch.randn(2, template.n_vertices, 3, dtype=torch.float64) * 5)
    maps = torch.randn(2, 3, 12, 12, dtype=torch.float64)
    assert torch.autograd.gradcheck(layout.to_map, (vertices.requires_grad_(),))
    assert torch.autograd.gradcheck(layout.to_vertices, (maps.clone().requires_grad_(),))
    assert torch.autograd.gradcheck(layout.stitch, (maps.clone().requires_grad_(),))
    assert torch.autograd.gradgradcheck(layout.to_vertices, (maps.clone().requires_grad_(),))


@pytest.mark.parametrize("suffix", [".safetensors", ".npz"])
def test_save_load_round_trip(tmp_path, small_exact, suffix):
    template, layout = small_exact
    frames = deforming_sequence(template, 3)
    layout.fit_scale(frames)
    layout.save(tmp_path / f"layout{suffix}")
    loaded = UVLayout.load(tmp_path / f"layout{suffix}")
    assert loaded.resolution == layout.resolution
    assert loaded.settings == layout.settings
    np.testing.assert_array_equal(loaded.scale_mm, layout.scale_mm)
    np.testing.assert_array_equal(loaded.mean_shape, layout.mean_shape)
    x = torch.from_numpy(frames)
    torch.testing.assert_close(loaded.to_map(x), layout.to_map(x), rtol=0, atol=0)
    maps = layout.to_map(x)
    torch.testing.assert_close(loaded.to(torch.device("cpu")).to_vertices(maps),
                               layout.to_vertices(maps), rtol=0, atol=0)
    with pytest.raises(InputError):
        UVLayout.load(tmp_path / "missing.safetensors")


def test_torch_backend_matches_scipy(small_exact, monkeypatch):
    """The torch CSR path (used on GPU) gives the same maps, vertices and gradients."""
    from clothreg.uv.operators import SparseOperator

    template, layout = small_exact
    x = torch.from_numpy(deforming_sequence(template, 2)).requires_grad_(True)
    maps = layout.to_map(x)
    back = layout.to_vertices(maps)
    (grad,) = torch.autograd.grad(back.square().sum(), x)
    monkeypatch.setattr(SparseOperator, "backend", "torch")
    x2 = x.detach().clone().requires_grad_(True)
    maps2 = layout.to_map(x2)
    back2 = layout.to_vertices(maps2)
    (grad2,) = torch.autograd.grad(back2.square().sum(), x2)
    torch.testing.assert_close(maps2, maps)
    torch.testing.assert_close(back2, back)
    torch.testing.assert_close(grad2, grad)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU")
def test_gpu_matches_cpu(small_exact):
    template, layout = small_exact
    x = torch.from_numpy(deforming_sequence(template, 2)).float()
    gpu = layout.to("cuda")
    torch.testing.assert_close(gpu.to_map(x.cuda()).cpu(), layout.to_map(x), atol=1e-4,
                               rtol=1e-4)


# --------------------------------------------------------------------------- the stage


def _tiny_dataset(tmp_path):
    from clothreg.dataset import GarmentData, write_garment

    template = grid_template(10)
    frames = deforming_sequence(template, 8).astype(np.float32)
    table = pd.DataFrame({"frame": np.arange(8), "clip": "c", "subject": "s",
                          "source": "sim"})
    write_garment(tmp_path / "norm", GarmentData(template.with_vertices(frames.mean(0)),
                                                 frames, table))
    split = ["train", "train", "interpolation", "train", "train", "train", "extrapolation",
             "train"]
    pd.DataFrame({"frame": np.arange(8), "clip": "c", "subject": "s", "split": split}
                 ).to_parquet(tmp_path / "splits.parquet")
    return frames, np.flatnonzero(np.array(split) == "train")


def test_bake_stage_writes_maps_layout_and_pngs(tmp_path):
    frames, train = _tiny_dataset(tmp_path)
    out = tmp_path / "uv"
    stats = bake_garment(tmp_path / "norm", tmp_path / "splits.parquet", out,
                         UVSettings(resolution=32))
    maps = np.load(out / "maps.npy")
    assert maps.shape == (len(train), 3, 32, 32) and maps.dtype == np.float32
    np.testing.assert_array_equal(np.load(out / "frames.npy"), train)
    layout = UVLayout.load(out / "layout.safetensors")
    np.testing.assert_allclose(maps[2], layout.to_map(frames[train[2]])[0].numpy(), atol=1e-5)
    assert (out / "mask.png").stat().st_size > 100
    assert json.loads((out / "stats.json").read_text())["train_frames"] == len(train)
    assert stats["round_trip_mean_rel"] < 0.05


def test_preview_draws_evenly_spaced_baked_maps(tmp_path):
    """preview-uv draws N of the baked maps, evenly spaced (the first and the last among
    them); a count past the maps draws them all."""
    from PIL import Image

    from clothreg.cli import main
    from clothreg.uv.previews import save_maps_png

    _tiny_dataset(tmp_path)
    uv = tmp_path / "uv"
    bake_garment(tmp_path / "norm", tmp_path / "splits.parquet", uv, UVSettings(resolution=32))
    layout, maps = UVLayout.load(uv / "layout.safetensors"), np.load(uv / "maps.npy")
    assert len(maps) >= 3

    def drawn(n: int) -> np.ndarray:
        out = tmp_path / f"previews_{n}"
        assert main(["preview-uv", "--layout", str(uv / "layout.safetensors"), "--maps",
                     str(uv / "maps.npy"), "--out", str(out), "-n", str(n)]) == 0
        return np.asarray(Image.open(out / "maps.png"))

    def expected(rows: list[int]) -> np.ndarray:
        save_maps_png(tmp_path / "expected.png", layout, maps[rows])
        return np.asarray(Image.open(tmp_path / "expected.png"))

    first_last = expected([0, len(maps) - 1])
    assert not np.array_equal(first_last, expected([0, 1]))
    np.testing.assert_array_equal(drawn(2), first_last)
    np.testing.assert_array_equal(drawn(len(maps) + 5), expected(list(range(len(maps)))))


def test_a_layout_path_that_is_no_layout_is_refused(tmp_path):
    """The maps given as the layout (an .npy, which numpy reads as one array, not an
    archive) was a TypeError traceback, an archive given as the maps an AttributeError."""
    _tiny_dataset(tmp_path)
    uv = tmp_path / "uv"
    bake_garment(tmp_path / "norm", tmp_path / "splits.parquet", uv, UVSettings(resolution=32))
    with pytest.raises(InputError, match=r"maps\.npy: not a UV layout"):
        UVLayout.load(uv / "maps.npy")
    (tmp_path / "maps.npz").write_bytes((uv / "maps.npy").read_bytes())
    with pytest.raises(InputError,
                       match=r"maps\.npz: cannot read UV layout \(not an \.npz archive"):
        UVLayout.load(tmp_path / "maps.npz")
    layout = UVLayout.load(uv / "layout.safetensors")
    layout.save(tmp_path / "layout.npz")
    assert UVLayout.load(tmp_path / "layout.npz").resolution == layout.resolution == 32
    from clothreg.io.read import load_maps

    with pytest.raises(InputError, match=r"layout\.npz: cannot read maps \(not an \.npy array"):
        load_maps(tmp_path / "layout.npz", 32)  # numpy's archive, which has no ndim
    # A folder is not "no such maps file", and a missing file says so in the same words.
    with pytest.raises(InputError, match=r"uv: cannot read maps \(Is a directory\)"):
        load_maps(uv, 32)
    with pytest.raises(InputError, match=r"gone\.npy: cannot read maps \(no such file\)"):
        load_maps(tmp_path / "gone.npy", 32)
    assert load_maps(uv / "maps.npy", 32).shape[1:] == (3, 32, 32)


def test_bake_stage_rejects_bad_splits(tmp_path):
    _tiny_dataset(tmp_path)
    pd.DataFrame({"frame": [0, 99], "split": ["train", "train"]}).to_parquet(
        tmp_path / "bad.parquet")
    with pytest.raises(InputError, match="out of range"):
        bake_garment(tmp_path / "norm", tmp_path / "bad.parquet", tmp_path / "uv",
                     UVSettings(resolution=32))
    assert not (tmp_path / "uv" / "maps.npy").exists()


def test_cli_bake_uv(tmp_path, monkeypatch, logged_params):
    from clothreg.cli import main

    _tiny_dataset(tmp_path)
    monkeypatch.setenv("CLOTHREG_RESULTS", str(tmp_path / "results"))
    assert main(["bake-uv", "--data", str(tmp_path / "norm"), "--splits",
                 str(tmp_path / "splits.parquet"), "--out", str(tmp_path / "uv"),
                 "--settings", '{"resolution": 16}', "--garment", "g"]) == 0
    assert (tmp_path / "uv" / "maps.npy").is_file()
    # Its MLflow run records the settings the bake read, not preview-uv's count.
    params = logged_params()["bake_uv/g"]
    assert params["resolution"] == "16" and params["threads"] == str(torch.get_num_threads())
    assert "previews" not in params
    assert main(["bake-uv", "--data", str(tmp_path / "nope"), "--splits",
                 str(tmp_path / "splits.parquet"), "--out", str(tmp_path / "uv2"),
                 "--settings", '{"resolution": 16}']) == 1
    assert main(["bake-uv", "--data", str(tmp_path / "norm"), "--splits",
                 str(tmp_path / "splits.parquet"), "--out", str(tmp_path / "uv3"),
                 "--settings", '{"resolution": 16, "refine": "best"}']) == 1
    assert not (tmp_path / "uv3").exists()


def test_demo_garments_round_trip_below_one_percent():
    """The demo config's garments at its R: mean round trip < 1 % of the displacement RMS
    (a smooth synthetic deformation of the sewn templates; the workflow's stats.json
    reports the same figure on the simulated training frames)."""
    import yaml

    from clothreg.sim.mannequin import envelope_subject
    from clothreg.sim.patterns import make_pattern, sew
    from clothreg.template import Template

    config = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    resolution = config["uv"]["resolution"]
    for garment in config["garments"].values():
        mesh = sew(make_pattern(garment["pattern"], envelope_subject()),
                   int(config["simulation"]["resolution"]))
        template = Template.from_arrays(mesh.vertices * 1000.0, mesh.faces, mesh.uvs,
                                        mesh.face_uvs)
        v = template.vertices
        displacement = np.stack([np.sin(v[:, 2] / 80 + 1) * 20 * np.cos(v[:, 0] / 90),
                                 np.cos(v[:, 1] / 100) * 15,
                                 np.sin(v[:, 0] / 70) * np.sin(v[:, 2] / 90) * 25], axis=1)
        layout = UVLayout.from_template(template, resolution, refine="auto")
        error = _round_trip(layout, v + displacement)
        rms = np.sqrt((displacement ** 2).sum(1).mean())
        assert error.mean() < 0.01 * rms, garment


def test_fit_box_uses_more_pixels_and_keeps_the_operators_consistent(tmp_path):
    template = grid_template(10)  # UVs fill only [0, 0.95] x [0, 0.45]
    frames = deforming_sequence(template, 2)
    plain = UVLayout.from_template(template, 32, refine="none")
    boxed = UVLayout.from_template(template, 32, refine="none", fit_box=True)
    assert boxed.mask_flat.sum() > 1.8 * plain.mask_flat.sum()
    uvs = boxed.layout_uvs(template.uvs)
    np.testing.assert_allclose(uvs.min(axis=0), 0.02)
    np.testing.assert_allclose(uvs.max(axis=0), 0.98)
    assert _round_trip(boxed, frames[1]).mean() < 0.85 * _round_trip(plain, frames[1]).mean()
    boxed.save(tmp_path / "boxed.safetensors")
    np.testing.assert_allclose(UVLayout.load(tmp_path / "boxed.safetensors")
                               .layout_uvs(template.uvs), uvs)
