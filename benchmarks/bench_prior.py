"""Diffusion prior: training steps/s (demo resolution and 256x256, batch 16), seconds per
unconditional sample (DDIM 50, stitched) and the cost of one guided step (forward +
backward through the U-Net, what registration pays per DDIM step and frame).

On a CPU-only machine the paper's 114M-parameter U-Net at 256x256 is far too slow to
time (minutes per step), so there the 256x256 entry uses the demo network and says so.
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
    from clothreg.prior.settings import PriorSettings
    from clothreg.template import Template
    from clothreg.uv.layout import UVLayout

REPO = Path(__file__).resolve().parents[1]
SHARED_TEMPLATE = REPO.parent / "shared" / "data" / "patterned_tshirt" / "template.obj"


def _prior_block(config: str) -> dict:
    return yaml.safe_load((REPO / "config" / config).read_text()).get("prior", {})


def _uv_resolution(config: str, default: int) -> int:
    block = yaml.safe_load((REPO / "config" / config).read_text()).get("uv", {})
    return int(block.get("resolution", default))


def _template():
    from clothreg.template import Template

    if SHARED_TEMPLATE.is_file():
        return Template.from_obj(SHARED_TEMPLATE), "real T-shirt (10186 vertices)"
    sys.path.insert(0, str(REPO / "tests"))
    from conftest import grid_template

    template = grid_template(60)
    return template, f"grid sheet ({template.n_vertices} vertices)"


def _peak_mb(device: torch.device) -> float | None:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    try:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    except ImportError:
        return None


def time_training(settings: PriorSettings, resolution: int, device: torch.device, steps: int,
                  warmup: int = 2) -> tuple[float, int]:
    """Seconds per training step (after ``warmup`` steps) and the parameter count."""
    from clothreg.prior.model import count_parameters
    from clothreg.prior.settings import PriorSettings
    from clothreg.prior.train import train

    settings = PriorSettings.from_dict({**settings.to_dict(), "steps": warmup + steps,
                                        "lr_warmup": 1, "log_every": 1})
    maps = np.random.default_rng(0).normal(size=(32, 3, resolution, resolution))
    mask = torch.ones(resolution, resolution, dtype=torch.bool)
    stamps: list[float] = []

    def stamp(step: int, losses: list[float]) -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        stamps.append(time.perf_counter())

    result = train(maps.astype(np.float32), mask, settings, seed=0, device=device,
                   on_log=stamp, progress=False)
    per_step = (stamps[-1] - stamps[warmup - 1]) / steps
    return per_step, count_parameters(result.unet)


def time_sampling(settings: PriorSettings, layout: UVLayout, device: torch.device, n: int) -> float:
    """Seconds per unconditional sample (DDIM S steps with stitching, batch n)."""
    from clothreg.prior.model import DiffusionPrior, build_unet
    from clothreg.prior.sample import ddim_sample

    torch.manual_seed(0)
    prior = DiffusionPrior(build_unet(settings, layout.resolution), layout, settings,
                           device).eval()
    ddim_sample(prior, 1, seed=0, steps=2)  # warm-up (operator caches, kernels)
    start = time.perf_counter()
    maps = ddim_sample(prior, n, seed=0, batch_size=n)
    prior.layout.to_vertices(maps)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - start) / n


def time_guided_step(settings: PriorSettings, layout: UVLayout, device: torch.device,
                     batch: int = 1, repeats: int = 5) -> float:
    """Seconds of one ε evaluation with the gradient of a loss on Ψ(x̂0) w.r.t. x_t."""
    from clothreg.prior.model import DiffusionPrior, build_unet
    from clothreg.prior.schedule import predict_x0

    torch.manual_seed(0)
    prior = DiffusionPrior(build_unet(settings, layout.resolution), layout, settings,
                           device).eval().requires_grad_(False)
    r = layout.resolution
    x = torch.randn(batch, 3, r, r, device=device)

    def step() -> None:
        x_t = x.detach().requires_grad_(True)
        eps = prior.eps(x_t, 500)
        x0 = predict_x0(x_t, eps, prior.alpha_bar(500))
        loss = prior.layout.to_vertices(x0).square().sum()
        torch.autograd.grad(loss, x_t)

    step()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    for _ in range(repeats):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - start) / repeats


def full_config_rows(device: torch.device, template: Template, common: dict) -> list[dict]:
    """What the full config's prior costs here: a training step, and a guided step (what
    registration pays per DDIM step and frame), with the implied totals of the config."""
    from clothreg.prior.settings import PriorSettings
    from clothreg.uv.layout import UVLayout

    full = PriorSettings.from_dict(_prior_block("full.yaml"))
    r = _uv_resolution("full.yaml", 128)
    per_step, params = time_training(full, r, device, steps=10 if device.type == "cuda" else 2,
                                     warmup=1)
    train_row = {**common, "name": f"train step, full-config U-Net, {r}x{r}, batch "
                 f"{full.batch_size}", "wall_s": per_step, "throughput": 1 / per_step,
                 "unit": "steps/s", "parameters": params, "peak_mem_mb": _peak_mb(device),
                 "hours_per_garment": full.steps * per_step / 3600}
    guided = time_guided_step(full, UVLayout.from_template(template, r), device, repeats=2)
    guided_row = {**common, "name": f"guided step (eps + grad through U-Net), full-config "
                  f"U-Net, {r}x{r}, batch 1", "wall_s": guided, "throughput": 1 / guided,
                  "unit": "steps/s", "per_frame_50_steps_s": 50 * guided}
    return [train_row, guided_row]


def run() -> list[dict]:
    from clothreg.device import resolve_device
    from clothreg.prior.settings import PriorSettings
    from clothreg.uv.layout import UVLayout

    device = resolve_device("auto")
    gpu = device.type == "cuda"
    demo = PriorSettings.from_dict(_prior_block("config.yaml"))
    paper = PriorSettings.from_dict(_prior_block("paper.yaml"))
    demo_r = _uv_resolution("config.yaml", 64)
    threads = torch.get_num_threads()
    if not gpu:
        torch.set_num_threads(demo.threads)  # what one demo training job gets
    template, template_name = _template()
    layout = UVLayout.from_template(template, demo_r)
    common = {"stage": "prior", "gpu": gpu, "device": str(device),
              "torch_threads": torch.get_num_threads(), "template": template_name}
    rows = []

    per_step, params = time_training(demo, demo_r, device, steps=10 if gpu else 6)
    rows.append({**common, "name": f"train step, demo U-Net, {demo_r}x{demo_r}, batch "
                 f"{demo.batch_size}", "wall_s": per_step, "throughput": 1 / per_step,
                 "unit": "steps/s", "parameters": params, "peak_mem_mb": _peak_mb(device)})

    big = paper if gpu else demo
    label = "paper U-Net" if gpu else "demo U-Net (paper U-Net needs a GPU)"
    big = PriorSettings.from_dict({**big.to_dict(), "batch_size": 16})
    per_step, params = time_training(big, 256, device, steps=10 if gpu else 2, warmup=1 if
                                     not gpu else 2)
    rows.append({**common, "name": f"train step, {label}, 256x256, batch 16",
                 "wall_s": per_step, "throughput": 1 / per_step, "unit": "steps/s",
                 "parameters": params, "peak_mem_mb": _peak_mb(device)})

    rows += full_config_rows(device, template, common)

    seconds = time_sampling(demo, layout, device, n=8)
    rows.append({**common, "name": f"unconditional sample, demo U-Net, {demo_r}x{demo_r}, "
                 f"DDIM {demo.sample_steps}, stitched (batch 8)", "wall_s": seconds,
                 "throughput": 1 / seconds, "unit": "samples/s"})
    guided = time_guided_step(demo, layout, device)
    rows.append({**common, "name": f"guided step (eps + grad through U-Net), demo U-Net, "
                 f"{demo_r}x{demo_r}, batch 1", "wall_s": guided, "throughput": 1 / guided,
                 "unit": "steps/s", "per_frame_50_steps_s": 50 * guided})
    if gpu:
        layout256 = UVLayout.from_template(template, 256)
        seconds = time_sampling(paper, layout256, device, n=8)
        rows.append({**common, "name": "unconditional sample, paper U-Net, 256x256, DDIM "
                     f"{paper.sample_steps}, stitched (batch 8)", "wall_s": seconds,
                     "throughput": 1 / seconds, "unit": "samples/s"})
        guided = time_guided_step(paper, layout256, device)
        rows.append({**common, "name": "guided step (eps + grad through U-Net), paper U-Net, "
                     "256x256, batch 1", "wall_s": guided, "throughput": 1 / guided,
                     "unit": "steps/s", "per_frame_50_steps_s": 50 * guided})
    torch.set_num_threads(threads)
    return rows


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2, default=str))
