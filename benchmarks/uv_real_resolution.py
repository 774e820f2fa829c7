"""The map resolution of config/real_tshirt.yaml: the UV round trip of the real T-shirt's
template (10,186 vertices) at R = 64, 96, 128, with that config's dilation and fit_box,
for refine ``auto`` (which applies none below 2 pixels a wedge) and ``smooth``.

The round trip |Ψ(Φ(V)) - V| of the template's two real frames (frame_4046 and the
skinned frame, rigidly aligned to it; a map holds the displacement from the template,
whose own round trip is zero) and the build time of each layout. The config takes the
smallest R whose mean round trip is at most 0.1 mm on both frames (issue 19).

``python -m benchmarks.uv_real_resolution`` writes
``benchmarks/results/uv_real_resolution.md``; skipped when ../shared is absent.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
import yaml

from benchmarks.bench_uv import TSHIRT, round_trip
from benchmarks.uv_paper_scale import real_frames
from clothreg.uv.layout import UVLayout

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "benchmarks" / "results" / "uv_real_resolution.md"
RESOLUTIONS = (64, 96, 128)
REFINES = ("auto", "smooth")


def measure(resolution: int, refine: str, uv: dict) -> list[str]:
    """One table row per real frame at ``resolution``."""
    template, frames = real_frames()
    start = time.perf_counter()
    layout = UVLayout.from_template(template, resolution, dilation=uv["dilation"],
                                    refine=refine, fit_box=uv["fit_box"])
    build_s = time.perf_counter() - start
    per_wedge = layout.mask_flat.sum() / layout.n_wedges
    rows = []
    for name, vertices in frames.items():
        error = round_trip(layout, vertices)
        rows.append(f"| {resolution} | {name} | {refine} ({layout.settings['refine_applied']}) | "
                    f"{per_wedge:.2f} | {build_s:.1f} | {error['mean_mm']:.3g} | "
                    f"{error['p99_mm']:.3g} | {error['max_mm']:.3g} |")
    return rows


def header(uv: dict) -> list[str]:
    return ["# UV round trip of the real T-shirt template (benchmarks/uv_real_resolution.py)",
            "", f"config/real_tshirt.yaml's dilation ({uv['dilation']}) and fit_box "
            f"({uv['fit_box']}); |Ψ(Φ(V)) − V| in mm; build seconds on 1 thread.", "",
            "| R | frame | refine (applied) | px/wedge | build s | mean | p99 | max |",
            "|---:|---|---|---:|---:|---:|---:|---:|"]


def main() -> None:
    if not (TSHIRT / "template.obj").is_file():
        print(f"skipped: {TSHIRT} missing")
        return
    torch.set_num_threads(1)
    uv = yaml.safe_load((REPO / "config" / "real_tshirt.yaml").read_text())["uv"]
    lines = header(uv)
    for resolution in RESOLUTIONS:
        for refine in REFINES:
            lines += measure(resolution, refine, uv)
            print(lines[-2], lines[-1], sep="\n", flush=True)
    OUT.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
