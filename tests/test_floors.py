"""Error floors and validation sweeps: a trained prior guided by the ground truth gets
closer than its unguided samples; sweeps read validation frames only."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import deforming_sequence, grid_template

from clothreg.errors import ConfigError
from clothreg.metrics import area_weighted_vertex_normals, vertex_error
from clothreg.registration.floors import (
    error_floors,
    floors_markdown,
    floors_summary,
    prior_floor,
    uv_round_trip,
)
from clothreg.registration.settings import RegistrationSettings
from clothreg.registration.tune import (
    COARSE_SETTING,
    candidates,
    changes_from_base,
    sweep_registration,
    sweeps_markdown,
)
from clothreg.scans import ScanSet

FLOOR_SETTINGS = RegistrationSettings(sample_steps=10, tau=4, final_repeats=2, batch_frames=4,
                                      rho=0.5)


@pytest.fixture(scope="module")
def trained_prior():
    """A tiny prior trained on 16 frames of a deforming seamed sheet (30 s on one core)."""
    from clothreg.prior.model import DiffusionPrior
    from clothreg.prior.settings import PriorSettings
    from clothreg.prior.train import train
    from clothreg.uv.layout import UVLayout

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    template = grid_template(10)
    frames = deforming_sequence(template, 16, seed=4).astype(np.float32)
    layout = UVLayout.from_template(template.with_vertices(frames.mean(0)), 16,
                                    refine_iterations=30)
    layout.fit_scale(frames)
    maps = layout.to_map(torch.as_tensor(frames)).numpy()
    settings = PriorSettings.from_dict({"block_out_channels": [16, 32], "norm_num_groups": 4,
                                        "steps": 300, "batch_size": 8, "lr": 3e-3,
                                        "lr_warmup": 10, "sample_steps": 10})
    result = train(maps, layout.mask, settings, seed=0, progress=False)
    prior = DiffusionPrior(result.ema_unet(settings, 16), layout, settings).eval()
    yield prior.requires_grad_(False), template, frames, maps
    torch.set_num_threads(before)


def test_prior_floor_is_below_the_unguided_sample_error(trained_prior):
    from clothreg.prior.sample import ddim_sample

    prior, _, frames, _ = trained_prior
    chosen = np.array([2, 9, 13])
    guided = prior_floor(prior, chosen, frames[chosen], FLOOR_SETTINGS, seed=0)
    with torch.no_grad():
        unguided = prior.layout.to_vertices(ddim_sample(prior, len(chosen), seed=0)).numpy()
    floor = np.mean([vertex_error(g, frames[f]) for g, f in zip(guided, chosen, strict=True)])
    free = np.mean([vertex_error(u, frames[f]) for u, f in zip(unguided, chosen, strict=True)])
    assert floor < 0.5 * free
    # The representation alone is lower still: the round trip bounds every floor.
    uv = np.mean([vertex_error(r, frames[f]) for r, f in
                  zip(uv_round_trip(prior.layout, frames[chosen]), chosen, strict=True)])
    assert uv < floor


def test_error_floors_table_and_summary(trained_prior):
    prior, template, frames, maps = trained_prior
    splits = pd.DataFrame({"frame": np.arange(16), "split": ["train"] * 10
                           + ["interpolation"] * 3 + ["extrapolation"] * 3})
    coarse = {f: frames[f] + 5.0 for f in range(16)}  # a constant 5 mm offset per vertex
    table = error_floors(prior, "sheet", splits, frames, template.faces, coarse, maps[:10],
                         np.array([30.0, 40.0]), FLOOR_SETTINGS, seed=0, per_split=2)
    coarse_rows = table[table["floor"] == "coarse"]
    np.testing.assert_allclose(coarse_rows["E_v"], 5.0 * np.sqrt(3), rtol=1e-5)
    assert set(table["split"]) == {"interpolation", "extrapolation", "samples"}
    assert len(table[table["floor"] == "prior"]) == 4  # two frames per split
    summary = pd.DataFrame({"method": ["ours", "vae", "arap"] * 2, "garment": "sheet",
                            "split": ["interpolation"] * 3 + ["extrapolation"] * 3,
                            "E_v": [3.0, 2.0, 4.0, 6.0, 7.0, 5.0]})
    cells = floors_summary(table, summary).set_index("split")
    assert cells.loc["interpolation", "best_other"] == "vae"
    assert cells.loc["extrapolation", "best_other_E_v"] == 5.0
    assert cells.loc["interpolation", "sample_nearest_train"] == 35.0
    assert "| sheet | interpolation |" in floors_markdown(floors_summary(table, summary))


def test_sweeps_read_validation_frames_only(trained_prior):
    prior, template, frames, _ = trained_prior
    splits = pd.DataFrame({"frame": np.arange(16), "split": ["train"] * 10
                           + ["interpolation"] * 2 + ["validation_interpolation"] * 2
                           + ["extrapolation"] * 1 + ["validation_extrapolation"] * 1})
    held = np.array([12, 13, 15])
    normals = np.stack([area_weighted_vertex_normals(v, template.faces) for v in frames[held]])
    # A scan set of the validation frames alone: reading a test frame would fail.
    scans = ScanSet(held, frames[held], normals.astype(np.float32))
    coarse = {int(f): frames[f] for f in held}
    table = sweep_registration(prior, scans, coarse, frames, template.faces, splits,
                               FLOOR_SETTINGS, {"rho": [0.1, 0.5]}, seed=0)
    assert set(table["frame"]) == set(held.tolist())
    assert set(table["setting"]) == {"base", "rho"}  # 0.5 is the base: not run twice
    assert set(table["split"]) == {"validation_interpolation", "validation_extrapolation"}
    summary = (table.groupby(["setting", "value", "split"], sort=False)["E_v"].mean()
               .reset_index().assign(garment="sheet"))
    assert "## rho" in sweeps_markdown(summary)


def test_sweeps_take_only_the_scanned_validation_frames(trained_prior):
    """`scans.validation_frames` may scan part of a validation split: the sweep picks its
    frames among the scanned ones (it used to pick from the split and fail)."""
    prior, template, frames, _ = trained_prior
    splits = pd.DataFrame({"frame": np.arange(16), "split": ["train"] * 10
                           + ["validation_interpolation"] * 4
                           + ["validation_extrapolation"] * 2})
    scanned = np.array([10, 13, 15])
    normals = np.stack([area_weighted_vertex_normals(v, template.faces)
                        for v in frames[scanned]])
    scans = ScanSet(scanned, frames[scanned], normals.astype(np.float32))
    table = sweep_registration(prior, scans, {int(f): frames[f] for f in scanned}, frames,
                               template.faces, splits, FLOOR_SETTINGS, {}, seed=0, per_split=2)
    assert sorted(set(table["frame"])) == [10, 13, 15]


def test_sweep_of_an_unknown_setting_is_refused():
    with pytest.raises(ConfigError, match="not a registration setting"):
        candidates(RegistrationSettings(), {"rhoo": [1.0]})


def _summary() -> pd.DataFrame:
    rows = [("base", "", "skirt1", "validation_interpolation", 4.0),
            ("base", "", "skirt1", "validation_extrapolation", 20.0),
            ("base", "", "tshirt1", "validation_interpolation", 6.0),
            ("rho", "0.6", "tshirt1", "validation_interpolation", 5.5),
            ("rho", "0.6", "skirt1", "validation_extrapolation", 20.3),
            ("rho", "0.6", "skirt1", "validation_interpolation", 4.1),
            (COARSE_SETTING, "2", "skirt1", "validation_interpolation", 7.5)]
    return pd.DataFrame(rows, columns=["setting", "value", "garment", "split", "E_v"])


def test_sweep_changes_are_taken_from_the_same_cell_of_the_base():
    changes = changes_from_base(_summary())
    rho = changes[changes["setting"] == "rho"].set_index(["garment", "split"])["change"]
    assert rho[("tshirt1", "validation_interpolation")] == pytest.approx(-0.5)
    assert rho[("skirt1", "validation_extrapolation")] == pytest.approx(0.3)
    assert rho[("skirt1", "validation_interpolation")] == pytest.approx(0.1)
    assert "base" not in set(changes["setting"])
    assert changes.loc[changes["setting"] == COARSE_SETTING, "change"].isna().all()


def test_sweep_curves_draw_every_setting(tmp_path):
    from clothreg.figures import sweep_curves

    sweep_curves(_summary(), tmp_path / "curves.png")
    assert (tmp_path / "curves.png").stat().st_size > 10_000
