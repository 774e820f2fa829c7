"""UV maps: round-trip accuracy on the real T-shirt and Φ / Ψ speed (batch 16, R = 256).

Round trip |Ψ(Φ(V)) - V| of frame_4046 after Procrustes to the template (displacement
RMS about 60 mm) at R = 64, 128, 256, for the plain barycentric bake and, where the
layout's ``refine="auto"`` applies it, the exact bake. Timings are medians (and
minima) of interleaved repetitions with 2 torch threads; on a shared machine they are
pessimistic.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from clothreg.procrustes import apply_rigid, kabsch
from clothreg.template import Template
from clothreg.uv.layout import UVLayout

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("CLOTHREG_SHARED", REPO.parent / "shared"))
TSHIRT = SHARED / "data" / "patterned_tshirt"
BATCH = 16
REPEATS = 25


def real_frame() -> tuple[Template, np.ndarray]:
    """The real T-shirt template and frame_4046 rigidly aligned to it (mm)."""
    import trimesh

    template = Template.from_obj(TSHIRT / "template.obj")
    frame = np.asarray(trimesh.load(TSHIRT / "frame_4046.ply", process=False).vertices,
                       dtype=np.float64)
    rotation, translation = kabsch(frame, template.vertices)
    return template, apply_rigid(frame, rotation, translation)


def round_trip(layout: UVLayout, vertices: np.ndarray) -> dict:
    with torch.no_grad():
        x = torch.from_numpy(vertices)[None]
        back = layout.to_vertices(layout.to_map(x))[0].numpy()
    error = np.linalg.norm(back - vertices, axis=1)
    return {"mean_mm": float(error.mean()), "p99_mm": float(np.percentile(error, 99)),
            "max_mm": float(error.max())}


def timings(layout: UVLayout, vertices: np.ndarray, device: str) -> dict[str, tuple]:
    """Median and minimum milliseconds of Φ, Ψ, stitch and a backward pass, interleaved."""
    layout = layout.to(device)
    rng = np.random.default_rng(0)
    batch = vertices[None] + rng.normal(scale=5.0, size=(BATCH, *vertices.shape))
    x = torch.tensor(batch, dtype=torch.float32, device=device)
    maps = layout.to_map(x)
    grad_x = x.clone().requires_grad_(True)

    def backward() -> None:
        layout.to_vertices(layout.to_map(grad_x)).square().sum().backward()

    def sync() -> None:
        if device != "cpu":
            torch.cuda.synchronize()

    calls = {"phi": lambda: layout.to_map(x), "psi": lambda: layout.to_vertices(maps),
             "stitch": lambda: layout.stitch(maps), "phi+psi backward": backward}
    times: dict[str, list[float]] = {name: [] for name in calls}
    with torch.no_grad():
        for name in ("phi", "psi", "stitch"):
            calls[name]()  # warm-up: builds the operator copies
    backward()
    for _ in range(REPEATS):
        for name, call in calls.items():
            sync()
            start = time.perf_counter()
            if name == "phi+psi backward":
                call()
            else:
                with torch.no_grad():
                    call()
            sync()
            times[name].append(time.perf_counter() - start)
    return {name: (float(np.median(t)) * 1e3, float(np.min(t)) * 1e3)
            for name, t in times.items()}


def run() -> list[dict]:
    torch.set_num_threads(2)
    if not (TSHIRT / "template.obj").is_file():
        return [{"stage": "uv", "name": "skipped: ../shared/data/patterned_tshirt missing",
                 "wall_s": 0.0}]
    template, vertices = real_frame()
    displacement_rms = float(np.sqrt(((vertices - template.vertices) ** 2).sum(1).mean()))
    entries = []
    layouts = {}
    for resolution in (64, 128, 256):
        for refine in ("none", "auto"):
            start = time.perf_counter()
            layout = UVLayout.from_template(template, resolution, refine=refine)
            build_s = time.perf_counter() - start
            applied = layout.settings["refine_applied"]
            if refine == "auto" and applied == "none":
                continue  # same operators as the plain bake
            layouts[(resolution, applied)] = layout
            entries.append({"stage": "uv", "name": f"round trip R={resolution} ({applied})",
                            "wall_s": build_s, "resolution": resolution, "refine": applied,
                            "displacement_rms_mm": displacement_rms,
                            "phi_nnz": int(layout.phi.nnz),
                            **round_trip(layout, vertices)})
    # 2 torch threads is the target setting; 1 thread is reported too because on an
    # oversubscribed machine torch's parallel regions wait for a descheduled thread.
    runs = [("cpu", 2), ("cpu", 1)] + ([("cuda", 2)] if torch.cuda.is_available() else [])
    for (resolution, applied), layout in layouts.items():
        if resolution != 256:
            continue
        for device, threads in runs:
            torch.set_num_threads(threads)
            start = time.perf_counter()
            result = timings(layout, vertices, device)
            wall = time.perf_counter() - start
            for name, (median, best) in result.items():
                entries.append({"stage": "uv",
                                "name": f"{name} B={BATCH} R=256 ({applied}, {device}, "
                                        f"{threads} thread{'s' if threads > 1 else ''})",
                                "wall_s": median / 1e3, "median_ms": median, "min_ms": best,
                                "throughput": BATCH / (median / 1e3), "unit": "maps/s",
                                "device": device, "gpu": device != "cpu",
                                "torch_threads": torch.get_num_threads(),
                                "bench_wall_s": wall})
    return entries


if __name__ == "__main__":
    for entry in run():
        print(entry)
