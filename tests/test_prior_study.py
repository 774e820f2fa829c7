"""benchmarks/prior_study.py: its recipes are valid prior settings, and its report tables
and draws the scored recipes (training and scoring need a finished run: docs/prior.md)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks import prior_study  # noqa: E402
from clothreg.prior.settings import PriorSettings  # noqa: E402


@pytest.mark.parametrize("name", sorted(prior_study.RECIPES))
def test_every_recipe_is_a_valid_prior_setting(name):
    config = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    overrides = prior_study.RECIPES[name]
    settings = PriorSettings.from_dict({**config["prior"], **overrides})
    for key, value in overrides.items():
        assert getattr(settings, key) == (tuple(value) if isinstance(value, list) else value)


def _rows(recipe: str, cpu_s: float, floor: float, ours: float) -> list[dict]:
    return [{"recipe": recipe, "train_cpu_s": cpu_s, "final_loss": 0.1, "split": split,
             "measure": measure, "E_v": value + offset, "E_pt": 0.0, "E_ps": 0.0}
            for split, offset in (("validation_interpolation", 0.0),
                                  ("validation_extrapolation", 10.0))
            for measure, value in (("prior_floor", floor), ("ours", ours))]


def test_report_tables_the_recipes_by_training_time(tmp_path, monkeypatch):
    monkeypatch.setattr(prior_study, "OUT", tmp_path)
    (tmp_path / "g").mkdir()
    # names in the other order than their times: the table is sorted by time
    (tmp_path / "g" / "a_slow.json").write_text(json.dumps(_rows("a_slow", 500.0, 0.2, 3.0)))
    (tmp_path / "g" / "b_fast.json").write_text(json.dumps(_rows("b_fast", 250.0, 0.5, 4.5)))
    prior_study.report("g")
    lines = (tmp_path / "g" / "study.md").read_text().splitlines()
    assert [line.split(" | ")[0] for line in lines[2:]] == ["| b_fast", "| a_slow"]
    header = [cell.strip() for cell in lines[0].strip("|").split("|")]
    fast = [cell.strip() for cell in lines[2].strip("|").split("|")]
    assert fast[1] == "250"
    assert fast[header.index("ours ext.")] == "14.50"
    assert fast[header.index("prior_floor int.")] == "0.50"
    assert (tmp_path / "g" / "study.png").stat().st_size > 10_000
