"""Registration: seconds per frame of guided DDIM (S = 50 + final repeats), at the demo
resolution with the demo network and at 256x256, on CPU or the GPU where there is one.

A prior with random weights costs the same as a trained one. At 256x256 on a CPU the
paper's 114M-parameter network takes minutes per step, so there (as in bench_prior) the
demo network is used at 256x256 and the entry says so; the paper reports 53.57 s per
frame on a V100 with its network.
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
    from clothreg.prior.model import DiffusionPrior
    from clothreg.template import Template

REPO = Path(__file__).resolve().parents[1]
STEPS_TIMED = 3


def _block(config: str, name: str) -> dict:
    return yaml.safe_load((REPO / "config" / config).read_text()).get(name, {})


def _prior(settings_block: dict, resolution: int, device: torch.device):
    from clothreg.prior.model import DiffusionPrior, build_unet
    from clothreg.prior.settings import PriorSettings
    from clothreg.uv.layout import UVLayout

    sys.path.insert(0, str(REPO / "tests"))
    from conftest import grid_template

    settings = PriorSettings.from_dict(settings_block)
    template = grid_template(40)  # 1600 vertices, like the demo garments
    layout = UVLayout.from_template(template, resolution)
    torch.manual_seed(0)
    return DiffusionPrior(build_unet(settings, resolution), layout, settings,
                          device).eval().requires_grad_(False), template


def seconds_per_frame(prior: DiffusionPrior, template: Template, batch: int, points: int) -> float:
    """Time a few guided steps of a batch and scale to S = 50 steps + 5 final repeats."""
    from clothreg.registration.guidance import MultiStageSchedule, PointToPlane, coarse_targets
    from clothreg.registration.sampler import guided_step

    device = next(prior.unet.parameters()).device
    rng = np.random.default_rng(0)
    verts = torch.as_tensor(template.vertices, dtype=torch.float32, device=device)
    targets = verts.expand(batch, -1, -1) + 5.0
    cloud = torch.as_tensor(rng.normal(size=(batch, points, 3)) * 100, dtype=torch.float32,
                            device=device)
    schedule = MultiStageSchedule(coarse_targets(targets), PointToPlane(cloud, cloud), tau=20)
    x = torch.randn(batch, 3, prior.resolution, prior.resolution, device=device)
    timesteps = prior.timesteps(50)
    guided_step(prior, x, timesteps[0], timesteps[1], schedule.term_at(50), 0.3)  # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for k in range(STEPS_TIMED):
        term = schedule.term_at(25 - k)  # point-to-plane steps: the dearer ones
        x = guided_step(prior, x, timesteps[25 + k], timesteps[26 + k], term, 0.3).x_prev
    if device.type == "cuda":
        torch.cuda.synchronize()
    per_step = (time.perf_counter() - start) / STEPS_TIMED
    return per_step * (50 + 5) / batch


def run() -> list[dict]:
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    torch.set_num_threads(2)
    demo_prior = _block("config.yaml", "prior")
    demo_reg = _block("config.yaml", "registration").get("defaults", {})
    demo_r = int(_block("config.yaml", "uv").get("resolution", 64))
    batch = int(demo_reg.get("batch_frames", 8))
    points = int(demo_reg.get("max_points", 8192))
    entries = []
    cases = [(f"demo network at {demo_r}x{demo_r}", demo_prior, demo_r)]
    if device.type == "cuda":
        cases.append(("paper network at 256x256", _block("paper.yaml", "prior"), 256))
    else:
        cases.append(("demo network at 256x256 (CPU: the paper's is too slow)", demo_prior, 256))
    for name, block, resolution in cases:
        prior, template = _prior(block, resolution, device)
        start = time.perf_counter()
        seconds = seconds_per_frame(prior, template, batch, points)
        entries.append({"stage": "registration", "name": f"guided DDIM, {name}",
                        "wall_s": time.perf_counter() - start, "throughput": 1 / seconds,
                        "unit": "frames/s", "seconds_per_frame": round(seconds, 3),
                        "batch_frames": batch, "scan_points": points,
                        "device": str(device)})
    return entries
