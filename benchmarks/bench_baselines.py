"""Baselines: seconds per frame of every Table-2 baseline at demo scale, and the training
time of the learned ones (PCA fit, VAE and 3D-CODED with the demo config's settings).

Demo scale without the pipeline's outputs: a 40x40 sheet (1600 vertices, about the demo
garments' size) with smooth random deformations, 64x64 UV maps, scans of 24000 points
sampled on the ground-truth surface and coarse targets = the ground truth smoothed.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
FRAMES = 4  # timed test frames per method


def _demo_block():
    from clothreg.baselines.settings import BaselinesSettings

    config = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    return BaselinesSettings.from_dict(config.get("baselines", {}))


def _case():
    import trimesh

    sys.path.insert(0, str(REPO / "tests"))
    from conftest import deforming_sequence, grid_template

    template = grid_template(40)
    train = deforming_sequence(template, n_frames=60, seed=0).astype(np.float32)
    test = deforming_sequence(template, n_frames=FRAMES, seed=1).astype(np.float32)
    points, normals = [], []
    for verts in test:
        mesh = trimesh.Trimesh(verts, template.faces, process=False)
        pts, face = trimesh.sample.sample_surface(mesh, 24000, seed=0)
        points.append(pts.astype(np.float32))
        normals.append(mesh.face_normals[face].astype(np.float32))
    return template, train, test, np.stack(points), np.stack(normals)


def training_row(model: str, begin: float, steps: int, losses: list[float]) -> dict:
    """The entry of one learned baseline's training, timed from ``begin``."""
    wall = time.perf_counter() - begin
    return {"stage": "baselines", "name": f"train {model} (demo settings)", "wall_s": wall,
            "steps": steps, "throughput": steps / wall, "unit": "steps/s",
            "loss_first": float(np.mean(losses[:10])), "loss_last": float(np.mean(losses[-10:]))}


def run() -> list[dict]:
    import tempfile

    with tempfile.TemporaryDirectory(prefix="bench_baselines_") as tmp:
        return _run(Path(tmp))


def _run(work: Path) -> list[dict]:
    from clothreg.baselines.coded import build_coded, make_coded_loss
    from clothreg.baselines.pca import fit_pca
    from clothreg.baselines.solve import frame_solver
    from clothreg.baselines.train import train_loop
    from clothreg.baselines.vae import build_vae, make_vae_loss
    from clothreg.io.model_folder import save_model_folder
    from clothreg.uv.layout import UVLayout

    torch.set_num_threads(1)
    settings = _demo_block()
    template, train, test, points, normals = _case()
    coarse = test + np.random.default_rng(0).normal(scale=2.0, size=test.shape).astype(np.float32)
    rows: list[dict] = []

    begin = time.perf_counter()
    prior = fit_pca(train, template.vertices, settings.pca.variance)
    prior.save(work / "pca", "bench")
    rows.append({"stage": "baselines", "name": "train pca", "wall_s": time.perf_counter() - begin,
                 "components": prior.n_components})

    layout = UVLayout.from_template(template, 64)
    layout.fit_scale(train)
    maps = layout.to_map(torch.as_tensor(train)).numpy()
    vae = settings.vae
    model = build_vae(vae, 64)
    begin = time.perf_counter()
    losses, _ = train_loop(model, make_vae_loss(model, maps, layout.mask, vae), vae.steps,
                           vae.lr, 0, "bench", progress=False)
    rows.append(training_row("vae", begin, vae.steps, losses))
    layout.save(work / "vae" / "layout.safetensors")
    save_model_folder(work / "vae", "vae", {"model": vae.model_dict(), "resolution": 64},
                      model.state_dict(), "bench")

    coded = settings.coded
    net = build_coded(coded, template.vertices)
    begin = time.perf_counter()
    losses, _ = train_loop(net, make_coded_loss(net, points.repeat(15, axis=0)[:60],
                                                np.repeat(test, 15, axis=0)[:60], coded),
                           coded.steps, coded.lr, 0, "bench", progress=False)
    rows.append(training_row("3dcoded", begin, coded.steps, losses))
    save_model_folder(work / "3dcoded", "3dcoded",
                      {"model": coded.model_dict(), "scale_mm": net.scale_mm},
                      net.state_dict(), "bench")

    from clothreg.methods import resolve
    from clothreg.template import keypoint_indices

    for method in ("lap_reg", "lap_precond", "arap", "pca", "pca_kp100", "vae", "vae_kp100",
                   "3dcoded", "3dcoded_opt"):
        spec = resolve(method, kind="baseline")
        indices = (keypoint_indices(template.n_vertices, spec.keypoints, 0) if spec.keypoints
                   else None)
        solve = frame_solver(spec.base, indices, template.vertices, template.faces, settings,
                              work / spec.model if spec.model else None)
        begin = time.perf_counter()
        for i in range(FRAMES):
            kp = None if indices is None else (indices, test[i][indices])
            solve(coarse[i], points[i], normals[i], kp, i)
        wall = time.perf_counter() - begin
        rows.append({"stage": "baselines", "name": f"{method} per frame", "wall_s": wall / FRAMES,
                     "throughput": FRAMES / wall, "unit": "frames/s"})
    return rows


if __name__ == "__main__":
    for row in run():
        print(row)
