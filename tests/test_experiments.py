"""The studies beside Table 2 (`clothreg study`): the noise, tau, seams, prediction and
cross-subject tables, their markdown and plot, from per-method metrics and registration
shards."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from clothreg.cli import main
from clothreg.config import validate_config
from clothreg.errors import ConfigError
from clothreg.evaluation import FRAME_COLUMNS
from clothreg.experiments import study_markdown, summarize_study, with_settings
from clothreg.registration.settings import RegistrationBlock

SPLITS = ["interpolation", "interpolation", "extrapolation", "extrapolation"]
REGISTRATION = {"defaults": {"sample_steps": 50, "tau": 20},
                "variants": {"ours": {}, "ours_tau40": {"tau": 40},
                             "ours_nostitch": {"stitch": False},
                             "ours_x0": {"prior": "prior_x0"}}}


def metrics(method: str, offset: float) -> pd.DataFrame:
    """Four frames of one method; E_v = offset + frame (mean per split: offset + 1.5 / 3.5);
    the fits of an offset of 6 mm or more failed."""
    frames = np.arange(4)
    return pd.DataFrame({"method": method, "garment": "g", "split": SPLITS, "frame": frames,
                         "E_v": offset + frames, "E_pt": offset / 2, "E_ps": offset / 4,
                         "seconds": 1.0, "p2p_rms_mm": 1.0, "within_5mm": 1.0,
                         "extent_ratio": 1.0, "failed": offset >= 6.0,
                         "problem": "far off" if offset >= 6.0 else ""})[FRAME_COLUMNS]


def write_tables(folder, offsets: dict[str, float]) -> list[str]:
    paths = []
    for method, offset in offsets.items():
        path = folder / f"{method}.parquet"
        metrics(method, offset).to_parquet(path)
        paths.append(str(path))
    return paths


def run_study(tmp_path, study: str, tables: list[str], *extra: str) -> int:
    return main(["study", "--study", study, "--tables", *tables, *extra,
                 "--settings", json.dumps(REGISTRATION), "--out", str(tmp_path / "t.parquet"),
                 "--out-md", str(tmp_path / "t.md"), "--plot", str(tmp_path / "t.png")])


def test_noise_rows_are_method_by_noise_level(tmp_path):
    offsets = {"ours": 1.0, "ours@gaussian_2": 3.0, "ours@laplace_3": 4.0, "pca": 2.0,
               "pca@gaussian_2": 5.0, "pca@laplace_3": 6.0}
    assert run_study(tmp_path, "noise", write_tables(tmp_path, offsets)) == 0
    table = pd.read_parquet(tmp_path / "t.parquet")
    assert list(dict.fromkeys(zip(table["method"], table["noise"], table["level_mm"],
                                  strict=True))) == [
        ("ours", "none", 0.0), ("ours", "gaussian", 2.0), ("ours", "laplace", 3.0),
        ("pca", "none", 0.0), ("pca", "gaussian", 2.0), ("pca", "laplace", 3.0)]
    for name, offset in offsets.items():
        method, _, noise = name.partition("@")
        kind = noise.rpartition("_")[0] or "none"
        rows = table[(table["method"] == method) & (table["noise"] == kind)]
        means = rows.set_index("split")["E_v"]
        assert means["interpolation"] == pytest.approx(offset + 0.5)
        assert means["extrapolation"] == pytest.approx(offset + 2.5)
        assert (rows["frames"] == 2).all()
    text = (tmp_path / "t.md").read_text()
    assert "| ours · clean | **1.50** | 0.50/0.25 |" in text
    assert "| pca · laplace 3 mm | 6.50 (2 failed) | 3.00/1.50 |" in text
    assert "failed the fit rule" in text and text.count("(2 failed)") == 2
    assert (tmp_path / "t.png").stat().st_size > 1000


def test_table3_reads_tau_from_the_variants(tmp_path):
    assert run_study(tmp_path, "table3",
                     write_tables(tmp_path, {"ours_tau40": 2.0, "ours": 1.0})) == 0
    table = pd.read_parquet(tmp_path / "t.parquet")
    block = RegistrationBlock.from_dict(REGISTRATION)
    assert dict(zip(table["method"], table["tau"], strict=False)) == {
        "ours_tau40": block.variant("ours_tau40").tau, "ours": block.variant("ours").tau}
    assert "| ours_tau40 · τ = 40 |" in (tmp_path / "t.md").read_text()


def test_seams_join_the_shards_seam_gaps(tmp_path):
    tables = write_tables(tmp_path, {"ours": 1.0, "ours_nostitch": 2.0})
    shards = []
    for method, scale in (("ours", 0.0), ("ours_nostitch", 1.0)):
        folder = tmp_path / "registration" / method / "g"
        folder.mkdir(parents=True)
        for shard, frames in enumerate((np.arange(2), np.arange(2, 4))):
            np.savez(folder / f"shard_{shard}.npz", frames=frames,
                     vertices=np.zeros((2, 3, 3)), seam_gap_mean_mm=scale * (frames + 1.0),
                     seam_gap_max_mm=scale * (frames + 1.0) * 2)
            shards.append(str(folder / f"shard_{shard}.npz"))
    assert run_study(tmp_path, "seams", tables, "--results", *shards) == 0
    table = pd.read_parquet(tmp_path / "t.parquet").set_index(["method", "split"])
    loose = table.loc[("ours_nostitch", "extrapolation")]
    assert not loose["stitch"] and table.loc[("ours", "interpolation"), "stitch"]
    # frames 2, 3: gaps 3, 4 (mean 3.5), largest 2 * 4
    assert (loose["seam_gap_mean_mm"], loose["seam_gap_max_mm"]) == (3.5, 8.0)
    assert table.loc[("ours", "extrapolation"), "seam_gap_max_mm"] == 0.0
    text = (tmp_path / "t.md").read_text()
    assert "seam gap mean/max" in text and "| ours_nostitch · not stitched |" in text


def test_bad_study_inputs_end_in_one_line(tmp_path, capsys):
    tables = write_tables(tmp_path, {"ours": 1.0})
    assert run_study(tmp_path, "nope", tables) == 1
    assert "'nope' is not a study" in capsys.readouterr().err
    assert run_study(tmp_path, "table3", write_tables(tmp_path, {"pca": 1.0})) == 1
    assert "table3: 'pca' is not a registration variant" in capsys.readouterr().err
    np.savez(tmp_path / "old.npz", frames=np.arange(4), vertices=np.zeros((4, 3, 3)))
    assert run_study(tmp_path, "seams", tables, "--results", str(tmp_path / "old.npz")) == 1
    assert "old.npz: no seam gaps" in capsys.readouterr().err


def test_summary_keeps_the_rows_in_the_given_order():
    frames = pd.concat([metrics("ours_tau40", 2.0), metrics("ours", 1.0)])
    variants = RegistrationBlock.from_dict(REGISTRATION)
    with_tau = with_settings(frames, "table3", {n: variants.variant(n)
                                                for n in variants.variants})
    summary = summarize_study(with_tau, "table3")
    assert list(dict.fromkeys(summary["method"])) == ["ours_tau40", "ours"]
    lines = study_markdown(summary, "table3").splitlines()
    assert lines[2].startswith("| ours_tau40 · τ = 40 | 2.50 |")
    assert lines[3].startswith("| ours · τ = 20 | **1.50** |")  # the column's lowest E_v


def test_a_study_on_a_garment_the_run_lacks_is_a_config_error():
    config = yaml.safe_load((Path(__file__).resolve().parents[1] / "config/smoke.yaml")
                            .read_text())
    config["experiments"]["garments"] = ["tshirt1", "skirt9"]
    with pytest.raises(ConfigError, match="experiments/garments: 'skirt9' is not a garment"):
        validate_config(config)


def test_prediction_rows_name_the_prior_each_variant_samples(tmp_path):
    assert run_study(tmp_path, "prediction",
                     write_tables(tmp_path, {"ours": 1.0, "ours_x0": 3.0})) == 0
    table = pd.read_parquet(tmp_path / "t.parquet")
    assert dict(zip(table["method"], table["prior"], strict=False)) == {
        "ours": "prior", "ours_x0": "prior_x0"}
    text = (tmp_path / "t.md").read_text()
    assert "| ours · prior |" in text and "| ours_x0 · prior_x0 |" in text


def smoke_config() -> dict:
    return yaml.safe_load((Path(__file__).resolve().parents[1] / "config/smoke.yaml")
                          .read_text())


def test_a_variant_naming_a_prior_the_config_lacks_is_a_config_error():
    config = smoke_config()
    config["registration"]["variants"]["ours_x0"] = {"prior": "prior_v"}
    with pytest.raises(ConfigError, match="ours_x0: prior 'prior_v' is neither"):
        validate_config(config)


def test_prior_variants_are_checked_like_the_prior_block():
    config = smoke_config()
    config["prior_variants"] = {"prior_x0": {"prediction": "x0"}}
    with pytest.raises(ConfigError, match="prior_variants/prior_x0"):
        validate_config(config)
    config["prior_variants"] = {"x0": {"prediction": "sample"}}
    with pytest.raises(ConfigError, match="x0"):
        validate_config(config)


def test_cross_subject_rows_are_methods_by_held_out_subject_and_their_mean(tmp_path):
    tables, splits = [], []
    for fold, subject in enumerate(("subject_00", "subject_01")):
        garment = f"g-fold{fold}"
        for method, offset in (("ours", 1.0 + fold), ("lap_reg", 3.0)):
            path = tmp_path / f"{method}_{fold}.parquet"
            rows = metrics(method, offset).assign(garment=garment, split="interpolation")
            rows.to_parquet(path)
            tables.append(str(path))
        table = pd.DataFrame({"frame": np.arange(6), "subject": [subject] * 4 + ["other"] * 2,
                              "split": ["interpolation"] * 4 + ["train"] * 2})
        table.to_parquet(tmp_path / f"{garment}.parquet")
        splits.append(str(tmp_path / f"{garment}.parquet"))
    assert run_study(tmp_path, "cross_subject", tables, "--splits", *splits) == 0
    table = pd.read_parquet(tmp_path / "t.parquet")
    e_v = table.set_index(["method", "subject"])["E_v"]
    assert e_v[("ours", "subject_00")] == pytest.approx(2.5)  # offset 1 + mean frame 1.5
    assert e_v[("ours", "subject_01")] == pytest.approx(3.5)
    assert e_v[("ours", "mean")] == pytest.approx(3.0)
    assert set(table["garment"]) == {"g"}
    assert table.loc[table["subject"] == "subject_01", "fold"].tolist() == [1, 1]
    text = (tmp_path / "t.md").read_text()
    assert "g · subject_00 int. E_v" in text and "g · mean int. E_v" in text
    assert "| ours | **2.50** | 0.50/0.25 | **3.50** | 1.00/0.50 | **3.00** | 0.75/0.38 |" in text
    assert run_study(tmp_path, "cross_subject", tables, "--splits", splits[0]) == 1


def test_the_cross_subject_study_needs_two_subjects():
    config = smoke_config()
    config["garments"]["tshirt1"]["subjects"] = ["subject_00"]
    with pytest.raises(ConfigError, match=r"tshirt1 has 1 subject \(garments/tshirt1/subjects\)"
                       r".*needs at least 2"):
        validate_config(config)
    config = smoke_config()
    del config["garments"]["tshirt1"]["subjects"]  # then simulation/subjects: one
    with pytest.raises(ConfigError, match=r"tshirt1 has 1 subject \(simulation/subjects\)"):
        validate_config(config)
    config = smoke_config()
    config["splits"]["subjects"] = ["subject_01"]  # tshirt1 has it, skirt1 does not
    with pytest.raises(ConfigError, match="splits/subjects: 'subject_01' is not simulated "
                       "for skirt1"):
        validate_config(config)
    config["simulation"]["subjects"] = ["subject_01"]
    validate_config(config)  # every garment has it now
    config = smoke_config()
    config["garments"]["skirt1"] = {"source": "ingest", "frames": "f", "template": "t.obj",
                                    "subjects": ["subject_00"]}
    with pytest.raises(ConfigError, match="garments/skirt1/subjects: only for source simulate"):
        validate_config(config)
