"""The benchmark runner's bookkeeping: which machine an entry was measured on."""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.__main__ import cpu_kind, kept_entries, markdown


def test_kept_entries_keep_their_own_cpu_and_never_take_the_last_runs(tmp_path: Path) -> None:
    latest = tmp_path / "latest.json"
    latest.write_text(json.dumps({
        "machine": {"date": "2026-12-20 10:00:00", "cpu": "CPU of the last run"},
        "entries": [
            {"module": "bench_a", "name": "old", "measured": "2026-12-14 05:40:27"},
            {"module": "bench_b", "name": "new", "cpu": "its own CPU"},
            {"module": "bench_c", "name": "rerun now"},
        ]}))
    kept = {e["name"]: e for e in kept_entries(latest, rerun={"bench_c"})}
    assert set(kept) == {"old", "new"}
    assert kept["old"]["cpu"] == "not recorded"
    assert kept["old"]["measured"] == "2026-12-14 05:40:27"
    assert kept["new"]["cpu"] == "its own CPU"
    assert kept["new"]["measured"] == "2026-12-20 10:00:00"


def test_cpu_kind_says_whether_bf16_is_native_and_the_table_shows_it() -> None:
    kind = cpu_kind()
    assert kind.endswith(" native bf16")  # "..., native bf16" or "..., no native bf16"
    info = {"date": "d", "cores": 2, "cpu": kind, "gpu": None, "python": "3.11"}
    text = markdown([{"stage": "s", "name": "n", "wall_s": 1.0, "cpu": kind}], info)
    assert text.count(kind) == 2  # the header and the entry's notes
