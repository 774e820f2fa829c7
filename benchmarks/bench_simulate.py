"""Embedded dataset simulation: the demo's two garments and the full config's four.

Garments run as separate processes, as the workflow's jobs do (one per core, at most
``CORES`` at a time); wall time is that of the whole set. Set
``CLOTHREG_BENCH_SIM=demo`` to skip the 4-garment full set (about 15 minutes).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CORES = int(os.environ.get("CLOTHREG_BENCH_CORES", "2"))


def _simulate(config: Path, garment: str, pattern: str, out: Path) -> tuple[float, float]:
    """(wall, CPU) seconds of one garment's simulation in its own process."""
    start = time.perf_counter()
    env = {**os.environ, "CLOTHREG_RUN": "bench", "CLOTHREG_RESULTS": str(out / "tracking")}
    # `time -f` would need GNU time; the child's own rusage comes back through wait4.
    log = out / f"{garment}.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "clothreg", "simulate", "--garment",
                                 garment, "--pattern", pattern, "--config", str(config),
                                 "--no-progress", "--out", str(out / garment)], env=env,
                                cwd=REPO, stdout=fh, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise RuntimeError(f"simulate {garment} failed: {log.read_text()[-2000:]}")
    return time.perf_counter() - start, usage.ru_utime + usage.ru_stime


def _bench(config_name: str) -> dict:
    import yaml

    from clothreg.sim.quality import garment_quality

    config = REPO / "config" / f"{config_name}.yaml"
    garments = yaml.safe_load(config.read_text())["garments"]
    sim = [(g, c["pattern"]) for g, c in garments.items() if c["source"] == "simulate"]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        start = time.perf_counter()
        with ThreadPoolExecutor(CORES) as pool:
            per_garment = list(pool.map(lambda gp: _simulate(config, *gp, out), sim))
        wall = time.perf_counter() - start
        frames, quality = 0, []
        for garment, _ in sim:
            summary, _ = garment_quality(out / garment)
            quality.append(summary.iloc[-1])
            frames += int(summary.iloc[-1]["frames"])
    return {"stage": "simulate", "name": f"{config_name}: {len(sim)} garments "
            f"({CORES} in parallel)", "wall_s": wall, "throughput": frames / wall,
            "unit": "frames/s", "frames": frames, "garments": len(sim),
            "per_garment_s": {g: round(s[0], 1) for (g, _), s in zip(sim, per_garment,
                                                                      strict=True)},
            "per_garment_cpu_s": {g: round(s[1], 1) for (g, _), s in zip(sim, per_garment,
                                                                          strict=True)},
            "max_median_strain": float(max(q["median_strain"] for q in quality)),
            "max_inside_share": float(max(q["inside_share"] for q in quality)),
            "min_wrinkle_vs_rest": float(min(q["wrinkle_vs_rest"] for q in quality)),
            "all_finite": bool(np.all([q["finite"] for q in quality]))}


def run() -> list[dict]:
    sets = ["config"] if os.environ.get("CLOTHREG_BENCH_SIM") == "demo" else ["config", "full"]
    return [_bench(name) for name in sets]


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
