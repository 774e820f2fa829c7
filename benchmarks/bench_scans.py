"""Scan synthesis end to end (load, render 7 views, fuse, write) at the demo settings.

On the real T-shirt (10186 vertices) when ../shared is there, else on a sheet of the same
size; the frames are the real frame with smooth per-frame deformations.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from clothreg.dataset import GarmentData, write_garment
from clothreg.scans.settings import ScanSettings
from clothreg.scans.stage import make_noisy_scans, synthesize_scans
from clothreg.splits import SplitSettings, write_splits

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("CLOTHREG_SHARED", REPO.parent / "shared"))
N_FRAMES = 60


def garment() -> tuple[GarmentData, str, str]:
    tshirt = SHARED / "data" / "patterned_tshirt"
    if (tshirt / "template.obj").is_file():
        import trimesh

        from clothreg.procrustes import apply_rigid, kabsch
        from clothreg.template import Template

        template = Template.from_obj(tshirt / "template.obj")
        frame = np.asarray(trimesh.load(tshirt / "frame_4046.ply", process=False).vertices)
        rot, trans = kabsch(frame, template.vertices)
        base, name, up = apply_rigid(frame, rot, trans), "real T-shirt", "-y"
    else:
        import sys

        sys.path.insert(0, str(REPO / "tests"))
        from conftest import grid_template

        template = grid_template(101)
        base, name, up = template.vertices, "sheet (../shared absent)", "z"
    phase = np.linspace(0, 2 * np.pi, N_FRAMES)[:, None]
    wave = 8.0 * np.sin(base[None, :, 0] / 40.0 + phase)
    vertices = (base[None] + wave[..., None] * np.array([0.0, 0.3, 1.0])).astype(np.float32)
    frames = pd.DataFrame({"frame": np.arange(N_FRAMES), "clip": "c", "subject": "s",
                           "source": "bench"})
    return GarmentData(template.with_vertices(base), vertices, frames, {}), name, up


def run() -> list[dict]:
    block = yaml.safe_load((REPO / "config" / "config.yaml").read_text())["scans"]
    data, name, up = garment()
    settings = ScanSettings.from_dict(
        {**block, "train_frames": 0, "quality_every": 0, "rig": block["rig"] | {"up_axis": up}})
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_garment(tmp / "data", data)
        write_splits(tmp / "data" / "frames.parquet", tmp / "splits.parquet",
                     settings=SplitSettings(stride=4))
        start, cpu_start = time.perf_counter(), time.process_time()
        result = synthesize_scans(tmp / "data", tmp / "splits.parquet", tmp / "scans", settings)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
        start = time.perf_counter()
        noisy = make_noisy_scans(tmp / "scans" / "test.npz", tmp / "scans" / "noisy.npz",
                                 "gaussian", 2.0)
        noise_wall = time.perf_counter() - start
    n = len(result.test) + len(result.train)
    return [{"stage": "scans", "name": f"render + fuse + write, demo settings ({name})",
             "wall_s": wall, "throughput": n / wall, "unit": "frames/s", "frames": n,
             "points": settings.points, "cameras": 7,
             "image": f"{settings.rig.width}x{settings.rig.height}",
             "render_fuse_fps": result.frames_per_second, "gpu": False,
             # CPU seconds of this process (all its threads) per frame: on a shared,
             # oversubscribed machine the wall-clock rate understates what 2 free cores do.
             "cpu_s_per_frame": cpu / n},
            {"stage": "scans", "name": "noisy variant (Gaussian 2 mm, normals re-estimated)",
             "wall_s": noise_wall, "throughput": len(noisy) / noise_wall, "unit": "frames/s",
             "frames": len(noisy), "points": settings.points, "gpu": False}]


if __name__ == "__main__":
    for entry in run():
        print(entry)
