"""`make bench-gpu`: the paper scale on one GPU, in one script of at most 8 minutes.

At config/paper.yaml's settings (its U-Net at its map resolution, S = 50, τ = 20, 5
final repeats, its scan points) on a 10k-vertex template (the real T-shirt when
../shared has it, else a 101 x 101 grid sheet), it measures:

- prior training steps per second, and the hours 100k steps imply;
- registration seconds per frame through the pipeline users run (`register_frames`),
  at batch 1 and at the best batch of a sweep, in fp32 and in bf16 autocast;
- SyNoRiM's seconds per frame;
- peak GPU memory of each.

Weights are random: a step costs the same as a trained one's. Results go to
benchmarks/results/gpu.{json,md}. Without a GPU it stops in one line; ``--device cpu``
runs the same measurements on the CPU with fewer steps (extrapolated, and said so) and
writes benchmarks/results/gpu_script_on_cpu.{json,md}.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import yaml

if TYPE_CHECKING:
    from clothreg.prior.model import DiffusionPrior
    from clothreg.registration.settings import RegistrationSettings
    from clothreg.template import Template

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
SHARED_TEMPLATE = REPO.parent / "shared" / "data" / "patterned_tshirt" / "template.obj"
PAPER = yaml.safe_load((REPO / "config" / "paper.yaml").read_text())
BATCHES = (1, 4, 8, 16, 32)
FRAMES_PER_BATCH_SIZE = 1  # batches timed per batch size (after one warm-up batch)


def paper_template() -> tuple[Template, str]:
    """The 10k-vertex template and its name."""
    from clothreg.template import Template

    if SHARED_TEMPLATE.is_file():
        return Template.from_obj(SHARED_TEMPLATE), "real T-shirt"
    sys.path.insert(0, str(REPO / "tests"))
    from conftest import grid_template

    return grid_template(101), "101 x 101 grid sheet"


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def peak_memory_mb(device: torch.device) -> float | None:
    if device.type != "cuda":
        return None
    return round(torch.cuda.max_memory_allocated(device) / 2**20, 1)


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def prior_training(device: torch.device, quick: bool) -> dict[str, Any]:
    """Steps per second of the paper's U-Net at its resolution and batch size."""
    from bench_prior import time_training

    from clothreg.prior.settings import PriorSettings

    paper = PriorSettings.from_dict({**PAPER["prior"], "device": str(device)})
    resolution = int(PAPER["uv"]["resolution"])
    # On the CPU a batch of 16 at 256x256 needs over 22 GB of activations (measured: the
    # kernel killed it on a 24 GB machine): one sample a step there, scaled by the batch.
    settings = paper.replace(batch_size=1) if quick else paper
    reset_peak(device)
    per_sample, parameters = time_training(settings, resolution, device,
                                           steps=1 if quick else 20, warmup=1 if quick else 3)
    per_step = per_sample * paper.batch_size / settings.batch_size
    return {"name": "prior training step", "resolution": resolution,
            "batch_size": paper.batch_size, "parameters": parameters,
            "extrapolated_from_batch": None if quick is False else settings.batch_size,
            "amp": settings.amp, "seconds_per_step": round(per_step, 4),
            "steps_per_second": round(1 / per_step, 3),
            "hours_for_100k_steps": round(100_000 * per_step / 3600, 2),
            "peak_gpu_mb": peak_memory_mb(device)}


def paper_prior(template: Template, device: torch.device) -> DiffusionPrior:
    from clothreg.prior.model import DiffusionPrior, build_unet
    from clothreg.prior.settings import PriorSettings
    from clothreg.uv.layout import UVLayout

    settings = PriorSettings.from_dict({**PAPER["prior"], "device": str(device)})
    resolution = int(PAPER["uv"]["resolution"])
    layout = UVLayout.from_template(template, resolution)
    torch.manual_seed(0)
    unet = build_unet(settings, resolution)
    return DiffusionPrior(unet, layout, settings, device).eval().requires_grad_(False)


def synthetic_scans(template: Template, frames: int, points: int,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Scans of the template itself (a step costs the same whatever the scan shows)."""
    import trimesh

    mesh = trimesh.Trimesh(template.vertices, template.faces, process=False)
    clouds, normals = [], []
    for i in range(frames):
        sample, face = trimesh.sample.sample_surface(mesh, points, seed=seed + i)
        clouds.append(sample)
        normals.append(mesh.face_normals[face])
    return np.stack(clouds).astype(np.float32), np.stack(normals).astype(np.float32)


def time_registration(prior: DiffusionPrior, template: Template,
                      settings: RegistrationSettings, paper: RegistrationSettings, batch: int,
                      precision: str, warmup: bool) -> dict[str, Any]:
    """One row: `register_frames` seconds per frame at this batch size and precision,
    scaled from ``settings``' steps to the paper's S + final repeats."""
    from clothreg.registration.pipeline import register_frames

    device = next(prior.unet.parameters()).device
    points = int(PAPER["scans"]["points"])
    skip = batch if warmup else 0  # one batch first: kernels, caches, compilation
    frames = skip + batch * FRAMES_PER_BATCH_SIZE
    clouds, normals = synthetic_scans(template, frames, points)
    targets = np.repeat(template.vertices[None].astype(np.float32), frames, 0)
    steps = settings.sample_steps + settings.final_repeats
    row = {"name": "registration", "precision": precision, "batch_frames": batch,
           "sample_steps": paper.sample_steps, "tau": paper.tau,
           "final_repeats": paper.final_repeats, "scan_points": points,
           "extrapolated_from_steps": None if settings == paper else steps}
    reset_peak(device)
    try:
        _, seconds = register_frames(prior, np.arange(frames), clouds, normals, targets,
                                     settings.replace(batch_frames=batch, precision=precision),
                                     seed=0, progress=False)
    except torch.OutOfMemoryError:
        return {**row, "error": "out of memory"}
    scale = (paper.sample_steps + paper.final_repeats) / steps
    return {**row, "seconds_per_frame": round(float(np.mean(seconds[skip:])) * scale, 4),
            "peak_gpu_mb": peak_memory_mb(device)}


def registration(prior: DiffusionPrior, template: Template, device: torch.device,
                 quick: bool) -> list[dict[str, Any]]:
    """A sweep of batch sizes and precisions, then the best of them with the U-Net
    under torch.compile (kept only where it measures faster)."""
    from clothreg.registration.settings import RegistrationBlock

    paper = RegistrationBlock.from_dict(PAPER["registration"]).variant("ours")
    if quick:  # the CPU: 3 early + 2 late steps and 1 final repeat, scaled up
        settings = paper.replace(sample_steps=5, tau=2, final_repeats=1)
        return [time_registration(prior, template, settings, paper, 1, "fp32", False)]
    rows = []
    for precision in ("fp32", "bf16"):
        for batch in BATCHES:
            rows.append(time_registration(prior, template, paper, paper, batch, precision, True))
            if "error" in rows[-1]:
                break
    best = min((r for r in rows if "error" not in r), key=lambda r: r["seconds_per_frame"])
    compiled = copy.copy(prior)
    compiled.unet = torch.compile(prior.unet)
    row = time_registration(compiled, template, paper, paper, best["batch_frames"],
                            best["precision"], True)
    return [*rows, {**row, "name": "registration, torch.compile U-Net"}]


def synorim(template: Template, device: torch.device) -> dict[str, Any]:
    """SyNoRiM's seconds per frame with the paper's network on the 10k template."""
    from clothreg.coarse.infer import SynorimRegistrar
    from clothreg.coarse.settings import SynorimSettings
    from clothreg.coarse.stage import model_config
    from clothreg.coarse.synorim import Synorim

    settings = SynorimSettings.from_dict({**PAPER["synorim"], "device": str(device)})
    points = int(PAPER["scans"]["points"])
    clouds, normals = synthetic_scans(template, 3, points)
    torch.manual_seed(0)
    model = Synorim(model_config(template.vertices, settings.model)).to(device)
    registrar = SynorimRegistrar(model, template.vertices, template.faces,
                                 passes=settings.infer.test_passes,
                                 iterations=settings.infer.test_iterations)
    reset_peak(device)
    registrar(clouds[0], normals[0])  # warm-up
    synchronize(device)
    start = time.perf_counter()
    for cloud, normal in zip(clouds[1:], normals[1:], strict=True):
        registrar(cloud, normal)
    synchronize(device)
    per_frame = (time.perf_counter() - start) / (len(clouds) - 1)
    return {"name": "synorim inference", "vertices": template.n_vertices,
            "scan_points": points, "seconds_per_frame": round(per_frame, 4),
            "peak_gpu_mb": peak_memory_mb(device)}


def markdown(info: dict[str, Any], rows: list[dict[str, Any]]) -> str:
    lines = [f"# GPU benchmark ({info['date']})", "",
             f"Device: {info['device_name']}; template: {info['template']} "
             f"({info['vertices']} vertices); settings: config/paper.yaml. "
             f"Wall time of the script: {info['wall_s']:.0f} s.", "",
             "| measurement | settings | result | peak GPU memory (MB) |", "|---|---|---|---:|"]
    for row in rows:
        keys = {"name", "seconds_per_frame", "seconds_per_step", "steps_per_second",
                "hours_for_100k_steps", "peak_gpu_mb", "error"}
        setting = ", ".join(f"{k}={v}" for k, v in row.items() if k not in keys and v is not None)
        if "error" in row:
            result = row["error"]
        elif "seconds_per_step" in row:
            result = (f"{row['steps_per_second']} steps/s; 100k steps = "
                      f"{row['hours_for_100k_steps']} h")
        else:
            result = f"{row['seconds_per_frame']} s/frame"
        lines.append(f"| {row['name']} | {setting} | {result} | {row.get('peak_gpu_mb') or ''} |")
    best = [r for r in rows if r["name"].startswith("registration") and "seconds_per_frame" in r]
    if best:
        top = min(best, key=lambda r: r["seconds_per_frame"])
        lines += ["", f"Best registration: {top['seconds_per_frame']} s/frame at batch "
                  f"{top['batch_frames']} ({top['precision']}, {top['name']}); the goal is "
                  "at most 2 s on one H100, the paper's 53.57 s on a V100."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda",
                        help="cuda (default) or cpu: the same measurements with fewer steps")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("bench-gpu: no CUDA GPU here (torch.cuda.is_available() is False); "
              "`python -m benchmarks.gpu --device cpu` runs the same measurements on the CPU",
              file=sys.stderr)
        return 1
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from clothreg.atomic import save_json, save_text
    from clothreg.device import resolve_device

    device = resolve_device(args.device)
    quick = device.type != "cuda"
    start = time.perf_counter()
    template, name = paper_template()
    rows = [prior_training(device, quick)]
    rows += registration(paper_prior(template, device), template, device, quick)
    rows.append(synorim(template, device))
    info = {"date": time.strftime("%Y-%m-%d %H:%M:%S"), "template": name,
            "vertices": template.n_vertices, "wall_s": time.perf_counter() - start,
            "device_name": torch.cuda.get_device_name(device) if device.type == "cuda"
            else f"CPU ({torch.get_num_threads()} threads)"}
    stem = "gpu" if device.type == "cuda" else "gpu_script_on_cpu"
    RESULTS.mkdir(parents=True, exist_ok=True)
    save_json(RESULTS / f"{stem}.json", {**info, "rows": rows})
    save_text(RESULTS / f"{stem}.md", markdown(info, rows))
    print(markdown(info, rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
