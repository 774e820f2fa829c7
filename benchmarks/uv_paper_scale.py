"""The UV bake at the paper's scale (R = 256, about 10k vertices): round trip and seam gap.

* The real T-shirt (``../shared/data/patterned_tshirt``, millimetres, 10186 vertices):
  frame_4046 and the skinned frame after Procrustes to the template; skipped cleanly
  when ../shared is absent.
* The simulated garments of ``config/paper.yaml`` (``simulation.resolution`` 10000),
  sewn at that resolution without simulating (metres -> mm) and deformed by a smooth
  field plus wrinkles (10 mm at a 60 mm wavelength).

For each: the round trip |Ψ(Φ(V)) - V| (mean / p99 / max, mm) and the seam gap (the
largest distance between the points the wedges of one seam vertex read, mm) of the
baked map, after ``stitch``, and after ``stitch`` of the map plus noise (0.1 of the
per-channel scale per pixel, as a sampler's intermediate map), for the plain bake, the
``refine`` that ``auto`` applies and (real T-shirt) ``smooth``.

``python -m benchmarks.uv_paper_scale`` writes ``benchmarks/results/uv_paper_scale.json``
and ``.md``. Build times are wall seconds on whatever machine runs it (2 shared cores
here: pessimistic).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from benchmarks.bench_uv import TSHIRT, round_trip
from clothreg.prior.quality import seam_gaps
from clothreg.template import Template
from clothreg.uv.layout import UVLayout

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
RESOLUTION = 256
NOISE = 0.1


def real_frames() -> tuple[Template, dict[str, np.ndarray]]:
    """The real T-shirt template and its two frames rigidly aligned to it (mm)."""
    import trimesh

    from clothreg.procrustes import apply_rigid, kabsch

    template = Template.from_obj(TSHIRT / "template.obj")
    frames = {}
    for name in ("frame_4046", "frame_skinned_004396"):
        frame = np.asarray(trimesh.load(TSHIRT / f"{name}.ply", process=False).vertices,
                           dtype=np.float64)
        rotation, translation = kabsch(frame, template.vertices)
        frames[name] = apply_rigid(frame, rotation, translation)
    return template, frames


def simulated_garments() -> dict[str, Template]:
    """The paper config's garments sewn at its resolution (no simulation), in mm."""
    from clothreg.sim.mannequin import envelope_subject
    from clothreg.sim.patterns import make_pattern, sew

    config = yaml.safe_load((REPO / "config" / "paper.yaml").read_text())
    resolution = int(config["simulation"]["resolution"])
    garments = {}
    for name, spec in config["garments"].items():
        mesh = sew(make_pattern(spec["pattern"], envelope_subject()), resolution)
        garments[name] = Template.from_arrays(mesh.vertices * 1000.0, mesh.faces, mesh.uvs,
                                              mesh.face_uvs)
    return garments


def deformed(vertices: np.ndarray) -> np.ndarray:
    """A smooth displacement (about 30 mm) plus 10 mm wrinkles of 60 mm wavelength."""
    v = vertices
    smooth = np.stack([np.sin(v[:, 2] / 80 + 1) * 20 * np.cos(v[:, 0] / 90),
                       np.cos(v[:, 1] / 100) * 15,
                       np.sin(v[:, 0] / 70) * np.sin(v[:, 2] / 90) * 25], axis=1)
    wrinkle = 10.0 * np.sin(2 * np.pi * (v[:, 0] + 0.5 * v[:, 2]) / 60.0)
    return v + smooth + wrinkle[:, None] * np.array([0.3, 1.0, 0.2])


def gap_stats(gaps: np.ndarray) -> dict:
    return {"mean_mm": float(gaps.mean()), "max_mm": float(gaps.max())}


def measure(template: Template, frames: dict[str, np.ndarray], refine: str,
            fit_box: bool = False) -> dict:
    start = time.perf_counter()
    layout = UVLayout.from_template(template, RESOLUTION, refine=refine, fit_box=fit_box)
    build_s = time.perf_counter() - start
    layout.fit_scale(np.stack(list(frames.values())))
    entry = {"refine": refine, "applied": layout.settings["refine_applied"],
             "fit_box": fit_box, "build_s": round(build_s, 1), "phi_nnz": int(layout.phi.nnz),
             "pixels_per_wedge": float(layout.mask_flat.sum() / layout.n_wedges),
             "phi_max_abs": float(np.abs(layout.phi.data).max()), "frames": {}}
    generator = torch.Generator().manual_seed(0)
    for name, vertices in frames.items():
        with torch.no_grad():
            maps = layout.to_map(torch.from_numpy(vertices)[None])
            noise = torch.randn(maps.shape, generator=generator, dtype=maps.dtype)
            noisy = maps + NOISE * noise * layout.mask
            entry["frames"][name] = {
                "displacement_rms_mm": float(np.sqrt(((vertices - template.vertices) ** 2)
                                                     .sum(1).mean())),
                "round_trip": round_trip(layout, vertices),
                "seam_gap_baked": gap_stats(seam_gaps(maps, layout)),
                "seam_gap_stitched": gap_stats(seam_gaps(layout.stitch(maps), layout)),
                "seam_gap_noisy_stitched": gap_stats(seam_gaps(layout.stitch(noisy),
                                                               layout)),
            }
    return entry


def run() -> dict:
    torch.set_num_threads(2)
    results: dict = {"resolution": RESOLUTION, "garments": {}}
    if (TSHIRT / "template.obj").is_file():
        template, frames = real_frames()
        results["garments"]["real tshirt (mm)"] = {
            "vertices": template.n_vertices,
            "bakes": [measure(template, frames, r) for r in ("none", "auto", "smooth")]}
    else:
        results["real_tshirt"] = "skipped: ../shared/data/patterned_tshirt missing"
    for name, template in simulated_garments().items():
        frames = {"deformed": deformed(template.vertices)}
        bakes = [measure(template, frames, r) for r in ("none", "auto")]
        if name == "tshirt1":  # the fit_box case (3.67 pixels a wedge)
            bakes.append(measure(template, frames, "auto", fit_box=True))
        results["garments"][f"{name} (sewn, paper resolution)"] = {
            "vertices": template.n_vertices, "bakes": bakes}
    return results


def markdown(results: dict) -> str:
    lines = [f"# UV bake at R = {results['resolution']} (benchmarks/uv_paper_scale.py)", "",
             "Round trip |Ψ(Φ(V)) − V| and seam gaps in mm (mean / p99 / max; mean / max).",
             ""]
    if "real_tshirt" in results:
        lines += [f"Real T-shirt: {results['real_tshirt']}", ""]
    lines += ["| garment | V | frame | refine (applied) | px/wedge | build s | Φ nnz | "
              "round trip | gap baked | gap stitched | gap noisy+stitched |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for garment, info in results["garments"].items():
        for bake in info["bakes"]:
            refine = f"{bake['refine']} ({bake['applied']})" + (", fit_box" if bake["fit_box"]
                                                                  else "")
            for frame, m in bake["frames"].items():
                rt = m["round_trip"]
                gaps = [m[k] for k in ("seam_gap_baked", "seam_gap_stitched",
                                       "seam_gap_noisy_stitched")]
                lines.append(
                    f"| {garment} | {info['vertices']} | {frame} | {refine} | "
                    f"{bake['pixels_per_wedge']:.2f} | {bake['build_s']} | {bake['phi_nnz']} | "
                    f"{rt['mean_mm']:.2g} / {rt['p99_mm']:.2g} / {rt['max_mm']:.2g} | "
                    + " | ".join(f"{g['mean_mm']:.2g} / {g['max_mm']:.2g}" for g in gaps)
                    + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    results = run()
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "uv_paper_scale.json").write_text(json.dumps(results, indent=1) + "\n")
    (RESULTS / "uv_paper_scale.md").write_text(markdown(results))
    print(markdown(results))


if __name__ == "__main__":
    main()
