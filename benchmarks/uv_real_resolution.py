"""The map resolution of config/real_tshirt.yaml, chosen on simulated frames of the real
T-shirt's template (10,186 vertices), never on its real frames (they are the test set).

A short simulation of that template with the config's own ``simulation`` block, but only
:data:`SIM_CLIPS` (plus the config's rare clip, its default ``extrapolation_clip``; no
validation clip): ``clothreg simulate`` and ``clothreg normalize`` as the workflow calls
them, the real frames appended by ``normalize --capture`` (aligned to the simulated mean
shape, as the test set is). The layout is built on that mean shape at R = 64, 96, 128
with the config's dilation and fit_box, for refine ``auto`` (none below 2 pixels a wedge)
and ``smooth``; the round trip |Ψ(Φ(V)) - V| is measured on every simulated frame. The
choice is the smallest R, and at it the cheaper refine, whose mean over the simulated
frames is at most 0.1 mm (issue 19). The real frames' round trip is printed beside it for
information only.

``python -m benchmarks.uv_real_resolution`` writes
``benchmarks/results/uv_real_resolution.md``; the simulated folders are kept in
``results/bench_uv_real/`` (about 5 minutes on one core the first time; delete it to
simulate again). Skipped when ../shared is absent.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from benchmarks.bench_uv import TSHIRT, round_trip
from clothreg.dataset import GarmentData, load_garment
from clothreg.splits import CAPTURE
from clothreg.uv.layout import UVLayout

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "real_tshirt.yaml"
OUT = REPO / "benchmarks" / "results" / "uv_real_resolution.md"
WORK = REPO / "results" / "bench_uv_real"
SIM_CLIPS = ["arm_raise"]
RESOLUTIONS = (64, 96, 128)
REFINES = ("auto", "smooth")  # cheapest first: auto applies none at these resolutions
LIMIT_MM = 0.1


def clothreg(*args: str) -> None:
    """One ``python -m clothreg`` command on one thread, as a workflow job runs it."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CLOTHREG_RUN": "bench",
           "CLOTHREG_RESULTS": str(WORK / "tracking")}
    subprocess.run([sys.executable, "-m", "clothreg", *args, "--overwrite"], check=True,
                   cwd=REPO, env=env)


def prepare(config: dict) -> GarmentData:
    """The short simulation, normalised, with the real frames appended (cached in WORK)."""
    normalized = WORK / "normalized"
    if not (normalized / "meta.json").is_file():
        garment = config["garments"]["real_tshirt"]
        capture = config["garments"][garment["test_frames"]]
        settings = {**config["simulation"], "clips": SIM_CLIPS,
                    "validation_clip": {"tshirt": None}}
        clothreg("simulate", "--garment", "real_tshirt", "--pattern", garment["pattern"],
                 "--template", garment["template"], "--settings", json.dumps(settings),
                 "--seed", str(config["seed"]), "--no-progress", "--out", str(WORK / "sim"))
        clothreg("ingest", "--frames", capture["frames"], "--template", capture["template"],
                 "--pattern", capture["files"], "--out", str(WORK / "capture"))
        clothreg("normalize", "--data", str(WORK / "sim"), "--capture", str(WORK / "capture"),
                 "--settings", json.dumps(config["normalize"]), "--out", str(normalized))
    return load_garment(normalized)


def frame_sets(data: GarmentData) -> dict[str, np.ndarray]:
    """The simulated frames (the choice) and the real ones (information), float64 mm."""
    captured = data.frames[CAPTURE].to_numpy(dtype=bool)
    vertices = data.vertices.astype(np.float64)
    return {"simulated": vertices[~captured], "real": vertices[captured]}


def measure(data: GarmentData, resolution: int, refine: str, uv: dict) -> dict:
    """Build time and per-frame round trips (mean, p99, max mm) of one layout."""
    start = time.perf_counter()
    layout = UVLayout.from_template(data.template, resolution, dilation=uv["dilation"],
                                    refine=refine, fit_box=uv["fit_box"])
    build_s = time.perf_counter() - start
    errors = {name: [round_trip(layout, frame) for frame in frames]
              for name, frames in frame_sets(data).items()}
    return {"resolution": resolution, "refine": refine,
            "applied": layout.settings["refine_applied"], "build_s": build_s,
            "per_wedge": float(layout.mask_flat.sum() / layout.n_wedges), "errors": errors}


def summary(errors: list[dict]) -> dict[str, float]:
    """Mean of the per-frame means, worst frame's mean, worst p99 and max."""
    means = [e["mean_mm"] for e in errors]
    return {"mean": float(np.mean(means)), "worst": max(means),
            "p99": max(e["p99_mm"] for e in errors), "max": max(e["max_mm"] for e in errors)}


def choose(results: list[dict]) -> dict | None:
    """The first (smallest R, cheapest refine) within the limit on the simulated frames."""
    return next((r for r in results if summary(r["errors"]["simulated"])["mean"] <= LIMIT_MM),
                None)


def table(results: list[dict], frames: str) -> list[str]:
    lines = ["| R | refine (applied) | px/wedge | build s | mean | worst frame | p99 | max |",
             "|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        s = summary(r["errors"][frames])
        lines.append(f"| {r['resolution']} | {r['refine']} ({r['applied']}) | "
                     f"{r['per_wedge']:.2f} | {r['build_s']:.1f} | {s['mean']:.3g} | "
                     f"{s['worst']:.3g} | {s['p99']:.3g} | {s['max']:.3g} |")
    return lines


def report(results: list[dict], data: GarmentData, uv: dict) -> list[str]:
    sets = frame_sets(data)
    chosen = choose(results)
    verdict = (f"**Chosen: R = {chosen['resolution']}, refine {chosen['refine']}** (the "
               f"smallest R, then the cheaper refine, with a mean round trip of at most "
               f"{LIMIT_MM} mm on the simulated frames)." if chosen else
               f"No setting is within {LIMIT_MM} mm on the simulated frames.")
    simulated = ~data.frames[CAPTURE].to_numpy(dtype=bool)
    clips = ", ".join(sorted(data.frames["clip"][simulated].unique()))
    return ["# UV round trip of the real T-shirt template (benchmarks/uv_real_resolution.py)",
            "", f"The layout is built on the mean shape of {len(sets['simulated'])} frames "
            f"simulated from the real template with config/real_tshirt.yaml's `simulation` "
            f"block, clips {clips} only, normalised as the workflow does; its dilation "
            f"({uv['dilation']}) and fit_box ({uv['fit_box']}). |Ψ(Φ(V)) − V| in mm per frame: "
            "the mean over the frames of each frame's mean, the worst frame's mean, the "
            "largest p99 and max; build seconds on 1 thread.", "",
            "## Simulated frames (the choice)", "", *table(results, "simulated"), "", verdict,
            "", f"## The {len(sets['real'])} real frames (test frames, not used for the choice)",
            "", "frame_4046 and frame_skinned_004396, aligned to the simulated mean shape by "
            "`normalize --capture`, as in the workflow.", "", *table(results, "real")]


def main() -> None:
    if not (TSHIRT / "template.obj").is_file():
        print(f"skipped: {TSHIRT} missing")
        return
    torch.set_num_threads(1)
    config = yaml.safe_load(CONFIG.read_text())
    data = prepare(config)
    results = []
    for resolution in RESOLUTIONS:
        for refine in REFINES:
            results.append(measure(data, resolution, refine, config["uv"]))
            print(table(results[-1:], "simulated")[-1], flush=True)
    OUT.write_text("\n".join(report(results, data, config["uv"])) + "\n")
    print(OUT.read_text())


if __name__ == "__main__":
    main()
