"""``register --model`` on one 2-million-point scan without normals (issue 18: at most
1 GB and 2 minutes). The points are sampled on the ground-truth surface of a test frame
of a finished run, in world coordinates; the scan keeps ``max_points`` of them, and the
normals are estimated on that subset. Run after the workflow::

    CLOTHREG_BENCH_RUN=results/demo python -m benchmarks bench_large_scan

Without a finished run the entry says so and nothing is timed.
"""

from __future__ import annotations

import multiprocessing
import os
import tempfile
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
POINTS = int(os.environ.get("CLOTHREG_BENCH_POINTS", "2000000"))


def dense_scan(results: Path, garment: str, path: Path) -> int:
    """Write POINTS surface points of the first test frame's world mesh (no normals)."""
    import open3d as o3d
    import trimesh

    from clothreg.dataset import load_garment
    from clothreg.procrustes import apply_rigid, load_transforms
    from clothreg.registration.stage import test_frames
    from clothreg.splits import load_splits

    data = load_garment(results / "normalized" / garment)
    frame = int(test_frames(load_splits(results / "splits" / f"{garment}.parquet"))["frame"][0])
    rotations, translations = load_transforms(results / "normalized" / garment)
    world = apply_rigid(data.vertices[frame].astype(np.float64), rotations[frame],
                        translations[frame])
    mesh = trimesh.Trimesh(world, data.template.faces, process=False)
    points, _ = trimesh.sample.sample_surface(mesh, POINTS, seed=0)
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(np.asarray(points))))
    return frame


def run() -> list[dict]:
    import torch

    from clothreg.bundle import load_bundle
    from clothreg.errors import ClothregWarning
    from clothreg.registration.inputs import read_scan
    from clothreg.registration.user_scans import ScanOptions, register_sequence

    results = Path(os.environ.get("CLOTHREG_BENCH_RUN", REPO / "results/demo"))
    garment = os.environ.get("CLOTHREG_BENCH_GARMENT", "tshirt1")
    bundle_dir = results / "bundles" / f"{garment}.clothreg"
    entry = {"stage": "registration", "name": f"register --model, one {POINTS:,}-point scan "
             f"of {results.name}/{garment}", "unit": "scans/s"}
    if not bundle_dir.is_dir():
        return [{**entry, "note": f"skipped: no {bundle_dir} (run the workflow first)"}]
    torch.set_num_threads(int(os.environ.get("CLOTHREG_BENCH_THREADS", "2")))
    with tempfile.TemporaryDirectory() as tmp:
        scan = Path(tmp) / "dense.ply"
        # Made in a child process: the peak memory of the entry is the registration's own.
        with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            frame = pool.submit(dense_scan, results, garment, scan).result()
        size_mb = scan.stat().st_size / 2**20
        bundle = load_bundle(bundle_dir)
        read_start = time.perf_counter()  # the read alone; register_sequence reads it again
        read_scan(scan, bundle.settings.max_points, bundle.seed)
        read_s = time.perf_counter() - read_start
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ClothregWarning)
            table = register_sequence(bundle, [scan], Path(tmp) / "out", bundle.settings,
                                      ScanOptions(seed=bundle.seed, progress=False))
        wall = time.perf_counter() - start
    return [{**entry, "wall_s": wall, "throughput": 1.0 / wall, "frame": frame,
             "file_mb": round(size_mb, 1), "read_s": round(read_s, 2),
             "failed": int(table["failed"].sum()),
             "within_5mm": round(float(table["within_5mm"].iloc[0]), 3),
             "within_budget": bool(wall <= 120.0)}]
