"""SyNoRiM inference seconds per frame at the demo scale.

The first budget, <= 2 s a frame, was set before the demo took 16 test passes (the mean of
16 random subsets' targets, chosen on validation frames, docs/coarse.md); each entry
records its ``test_passes``; on one AVX2 core 16 passes cost 1.9-2.3 s a frame (2026-12-24).

Inference cost does not depend on the trained weights, so an untrained model with the demo
config's architecture is timed on a demo-sized template (~3k vertices) and on one the
real T-shirt's size (~10k), each against a scan of the demo's ``scans.points`` points.
One training step (stage 2, the costlier one), plain and restarted from the model's own
result (``bootstrap_prob``), is timed too.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import yaml

if TYPE_CHECKING:
    from clothreg.coarse.synorim import Synorim
    from clothreg.coarse.train import TrainingData

REPO = Path(__file__).resolve().parents[1]
FRAMES = 5


def _demo_settings():
    from clothreg.coarse.settings import SynorimSettings

    config = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    return SynorimSettings.from_dict(config.get("synorim", {})), int(config["scans"]["points"])


def _problem(n_side: int, n_points: int):
    sys.path.insert(0, str(REPO / "tests"))
    import trimesh
    from conftest import deforming_sequence, grid_template

    template = grid_template(n_side, seam=False)
    frames = deforming_sequence(template, n_frames=FRAMES, seed=0)
    scans = []
    for i, f in enumerate(frames):
        mesh = trimesh.Trimesh(f, template.faces, process=False)
        points, face = trimesh.sample.sample_surface(mesh, n_points, seed=i)
        scans.append((points.astype(np.float32), mesh.face_normals[face].astype(np.float32)))
    return template, frames, scans


def _step_seconds(model: Synorim, data: TrainingData, bootstrap: bool) -> float:
    """Seconds of one stage-2 step, plain or restarted from the model's own result."""
    from clothreg.coarse.train import bootstrapped, flow_loss, sample_pair

    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for i in range(FRAMES):
        pair = sample_pair(data, i, model.config, rng)
        if bootstrap:
            pair = bootstrapped(model, pair, data)
        loss, _ = flow_loss(model, pair, False, 0.5)
        loss.backward()
    return (time.perf_counter() - start) / FRAMES


def run() -> list[dict]:
    from clothreg.coarse.infer import SynorimRegistrar
    from clothreg.coarse.stage import model_config
    from clothreg.coarse.synorim import Synorim
    from clothreg.coarse.train import TrainingData

    synorim, n_points = _demo_settings()
    threads = synorim.threads  # the demo config's threads per job
    infer, training = synorim.infer, synorim.train
    torch.set_num_threads(threads)
    rows = []
    for n_side, label in ((55, "demo-sized"), (101, "real-T-shirt-sized")):
        template, frames, scans = _problem(n_side, n_points)
        mean = template.vertices
        torch.manual_seed(0)
        model = Synorim(model_config(mean, synorim.model))
        start = time.perf_counter()
        registrar = SynorimRegistrar(model, mean, template.faces,
                                     passes=infer.test_passes,
                                     iterations=infer.test_iterations)
        setup_s = time.perf_counter() - start
        start = time.perf_counter()
        for points, scan_normals in scans:
            registrar(points, scan_normals)
        per_frame = (time.perf_counter() - start) / len(scans)
        rows.append({"stage": "coarse", "name": f"synorim inference ({label})",
                     "wall_s": per_frame, "throughput": 1.0 / per_frame, "unit": "frames/s",
                     "vertices": template.n_vertices, "scan_points": n_points,
                     "setup_s": setup_s, "gpu": False, "threads": threads,
                     "test_passes": infer.test_passes,
                     "test_iterations": infer.test_iterations})
        if label == "demo-sized":
            data = TrainingData(mean, template.faces, frames.astype(np.float32),
                                [s[0] for s in scans], [s[1] for s in scans],
                                np.arange(FRAMES))
            step = _step_seconds(model, data, bootstrap=False)
            restarted = _step_seconds(model, data, bootstrap=True)
            basis_s = training.basis_steps * (step + training.bootstrap_prob * (restarted - step))
            rows.append({"stage": "coarse", "name": "synorim training step (stage 2)",
                         "wall_s": step, "throughput": 1.0 / step, "unit": "steps/s",
                         "vertices": template.n_vertices, "gpu": False, "threads": threads,
                         "bootstrapped_step_s": restarted,
                         "demo_train_s_estimate": step * training.descriptor_steps * 0.4
                         + basis_s})
    return rows


if __name__ == "__main__":
    for row in run():
        print(row)
