"""``register --model`` on a folder of scans: seconds per scan once the bundle is loaded,
against the workflow's seconds per frame (SyNoRiM's ``infer_coarse`` + ``register_shard``).

Issue 18's budget: at most 2x the workflow's per-frame seconds, at the demo scale. The
scans are test scans of a finished run exported as world-coordinate PLYs (as a user's
capture gives them); the bundle is the run's ``bundles/<garment>.clothreg`` (made by
``export_model``). Run after the workflow::

    CLOTHREG_BENCH_RUN=results/demo CLOTHREG_BENCH_GARMENT=tshirt1 python -m benchmarks \
        bench_register_scans

(every garment of the run's bundles without ``CLOTHREG_BENCH_GARMENT``).

Without a finished run the entry says so and nothing is timed.
"""

from __future__ import annotations

import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SCANS = int(os.environ.get("CLOTHREG_BENCH_SCANS", "10"))


def workflow_seconds(run: Path, garment: str) -> float:
    """Mean seconds per test frame of the workflow: SyNoRiM targets + guided sampling."""
    from clothreg.evaluation import load_result

    coarse = load_result(run / "coarse/synorim" / garment / "test.npz")[2]
    shards = sorted((run / "registration/ours" / garment).glob("shard_*.npz"))
    sampler = np.concatenate([load_result(p)[2] for p in shards])
    return float(np.mean(coarse) + np.mean(sampler))


def run() -> list[dict]:
    results = Path(os.environ.get("CLOTHREG_BENCH_RUN", REPO / "results/demo"))
    chosen = os.environ.get("CLOTHREG_BENCH_GARMENT")
    garments = [chosen] if chosen else sorted(
        p.name.removesuffix(".clothreg") for p in (results / "bundles").glob("*.clothreg"))
    return [entry for garment in garments or ["tshirt1"]
            for entry in garment_entry(results, garment)]


def garment_entry(results: Path, garment: str) -> list[dict]:
    import torch

    from clothreg.bundle import load_bundle
    from clothreg.errors import ClothregWarning
    from clothreg.registration.user_scans import ScanOptions, register_sequence, scan_files
    from clothreg.scans.export import export_scans_ply

    bundle_dir = results / "bundles" / f"{garment}.clothreg"
    entry = {"stage": "registration", "name": f"register --model, {SCANS} scans of "
             f"{results.name}/{garment}", "unit": "scans/s"}
    if not bundle_dir.is_dir():
        return [{**entry, "note": f"skipped: no {bundle_dir} (run the workflow first)"}]
    torch.set_num_threads(int(os.environ.get("CLOTHREG_BENCH_THREADS", "2")))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "scans"
        export_scans_ply(results / "scans" / garment / "test.npz",
                         results / "normalized" / garment, folder, SCANS)
        start = time.perf_counter()
        bundle = load_bundle(bundle_dir)
        load_s = time.perf_counter() - start
        start = time.perf_counter()
        with warnings.catch_warnings():  # failed fits are counted in the entry
            warnings.simplefilter("ignore", ClothregWarning)
            table = register_sequence(bundle, scan_files([folder]), Path(tmp) / "out",
                                      bundle.settings,
                                      ScanOptions(seed=bundle.seed, progress=False))
        wall = time.perf_counter() - start
    per_scan = wall / len(table)
    reference = workflow_seconds(results, garment)
    return [{**entry, "wall_s": wall, "throughput": 1.0 / per_scan,
             "seconds_per_scan": round(per_scan, 3), "load_s": round(load_s, 2),
             "workflow_seconds_per_frame": round(reference, 3),
             "ratio_to_workflow": round(per_scan / reference, 2),
             "failed": int(table["failed"].sum()),
             "within_5mm_median": round(float(table["within_5mm"].median()), 3)}]
