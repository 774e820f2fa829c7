"""DAG scale: `snakemake -n` of the paper config (4 garments, ~13k frames) within 60 s.

Two measurements in a fresh working directory:

- ``dryrun_fresh``: nothing built yet (the splits checkpoint is unresolved, so the
  per-frame registration shards are not in the DAG yet);
- ``dryrun_13k_frames``: every garment's data, normalised data and splits present, as
  after the first stages of a real paper run, so that the checkpoint resolves and the
  DAG holds every per-shard job of ~13k frames. The garments are real dataset folders
  (written by ``write_garment``, normalised and split by the stages' own functions) with
  a 16-vertex template, so that they are cheap to make while every input function that
  reads them sees the paper's frame counts.

Jobs are counted from Snakemake's job-stats table, so rules added later are measured too.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "config" / "paper.yaml"
TOTAL_FRAMES = 13_000  # the paper's dataset: about 13k frames over 4 garments
SUBJECTS = 4


def dry_run(work: Path) -> tuple[float, int, dict[str, int], str]:
    cmd = [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "-d", str(work),
           "--configfile", str(PAPER), "-n", "--quiet", "rules"]
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    start = time.perf_counter()
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    wall = time.perf_counter() - start
    text = result.stdout + result.stderr
    if result.returncode != 0:
        raise RuntimeError(f"snakemake -n failed: {text.strip().splitlines()[-3:]}")
    counts = {m.group(1): int(m.group(2))
              for m in re.finditer(r"^(\w+)\s+(\d+)\s*$", text, re.MULTILINE)}
    total = counts.pop("total", sum(counts.values()))
    return wall, total, counts, text


def frames_table(n_frames: int, garment: str) -> pd.DataFrame:
    per_subject = n_frames // SUBJECTS
    clip_len = 120
    rows = []
    for subject in range(SUBJECTS):
        count = per_subject + (n_frames - per_subject * SUBJECTS if subject == 0 else 0)
        for i in range(count):
            clip = i // clip_len
            rows.append({"clip": f"clip_{clip:02d}", "subject": f"subject_{subject:02d}",
                         "source": f"simulate:{garment}", "extrapolation": clip == 0})
    table = pd.DataFrame(rows)
    table.insert(0, "frame", np.arange(len(table), dtype=np.int64))
    return table


def lay_out_first_stages(work: Path, config: dict) -> int:
    """Data, normalised data and splits of every garment, as the real stages write them."""
    sys.path.insert(0, str(REPO / "tests"))
    from conftest import grid_template

    from clothreg.dataset import GarmentData, write_garment
    from clothreg.procrustes import NormalizeSettings, normalize_garment
    from clothreg.splits import SplitSettings, write_splits

    results = work / "results" / config["run"]
    garments = sorted(config["garments"])
    per_garment = TOTAL_FRAMES // len(garments)
    template = grid_template(4)
    rng = np.random.default_rng(0)
    splits_cfg = config.get("splits", {})
    for garment in garments:
        frames = frames_table(per_garment, garment)
        vertices = template.vertices[None] + rng.normal(scale=2.0, size=(len(frames),
                                                                         template.n_vertices, 3))
        data = GarmentData(template, vertices.astype(np.float32), frames,
                           {"garment": garment, "source": "simulate"})
        write_garment(results / "data" / garment, data)
        time.sleep(0.01)  # outputs strictly newer than their inputs
        normalize_garment(results / "data" / garment, results / "normalized" / garment,
                          NormalizeSettings(tol_mm=1e-3, max_iter=5))
        time.sleep(0.01)
        write_splits(results / "normalized" / garment / "frames.parquet",
                     results / "splits" / f"{garment}.parquet",
                     results / "splits" / f"{garment}_cross_subject.parquet",
                     SplitSettings.from_dict(splits_cfg))
    return per_garment * len(garments)


def run() -> list[dict]:
    config = yaml.safe_load(PAPER.read_text())
    entries = []
    with tempfile.TemporaryDirectory() as tmp:
        fresh = Path(tmp) / "fresh"
        wall, jobs, counts, _ = dry_run(fresh)
        entries.append({"stage": "cluster", "name": "dryrun_fresh", "wall_s": round(wall, 2),
                        "jobs": jobs, "within_60s": wall < 60})
        built = Path(tmp) / "built"
        frames = lay_out_first_stages(built, config)
        wall, jobs, counts, _ = dry_run(built)
        biggest = max(counts.items(), key=lambda kv: kv[1]) if counts else ("-", 0)
        entries.append({"stage": "cluster", "name": "dryrun_13k_frames",
                        "wall_s": round(wall, 2), "throughput": jobs / wall, "unit": "jobs/s",
                        "frames": frames, "jobs": jobs,
                        "largest_rule": f"{biggest[0]}x{biggest[1]}", "within_60s": wall < 60})
    return entries


if __name__ == "__main__":
    for entry in run():
        print(entry)
