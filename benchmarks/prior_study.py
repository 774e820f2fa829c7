"""Prior recipe study: validation E_v against the prior's training CPU time.

Trains one prior per recipe on a finished run's training maps (same layout, seed and
thread count as the workflow's `train_prior`), then scores each on the **validation**
frames only:

* the prior floor (the sampler guided by every ground-truth vertex at every step): how
  close the prior can get to a held-out frame at all;
* the method itself (SyNoRiM validation targets, then point-to-plane), with the
  registration settings of the config's `ours` variant.

Usage (after `make run` or `snakemake --configfile config/config.yaml`; two processes
share the two cores)::

    python -m benchmarks.prior_study --config config/config.yaml --garment tshirt1 \
        --recipes eps_400 v_400 ...      # one process per core, any subset
    python -m benchmarks.prior_study --config config/config.yaml --report

Each recipe's rows land in ``benchmarks/results/prior_study/<garment>/<recipe>.json``
(a recipe already there is skipped; delete it to score again: the trained prior is kept
in ``results/<run>/prior_study/<garment>/<recipe>/``); ``--report`` writes ``study.md``
and ``study.png`` beside them. The test sets are never read.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import torch
import yaml

if TYPE_CHECKING:
    from clothreg.prior.model import DiffusionPrior
    from clothreg.registration.settings import RegistrationSettings

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "benchmarks" / "results" / "prior_study"
WIDE = {"block_out_channels": [32, 64, 128, 128]}
NARROW = {"block_out_channels": [8, 16, 32, 32]}
# name -> overrides of the config's prior block: the paper's ε-prediction, x0 and v, the
# min-SNR weighting, two budgets, three network widths and two learning rates.
RECIPES: dict[str, dict] = {
    "eps_400": {"steps": 400},
    "eps_800": {"steps": 800},
    "eps_1600": {"steps": 1600},
    "x0_400": {"steps": 400, "prediction": "sample"},
    "v_400": {"steps": 400, "prediction": "v_prediction"},
    "v_800": {"steps": 800, "prediction": "v_prediction"},
    "eps_minsnr_400": {"steps": 400, "loss_weighting": "min_snr"},
    "eps_minsnr_800": {"steps": 800, "loss_weighting": "min_snr"},
    "v_minsnr_400": {"steps": 400, "prediction": "v_prediction", "loss_weighting": "min_snr"},
    "x0_minsnr_400": {"steps": 400, "prediction": "sample", "loss_weighting": "min_snr"},
    "eps_lr1e-3_400": {"steps": 400, "lr": 1e-3},
    "eps_lr4e-3_400": {"steps": 400, "lr": 4e-3},
    "eps_wide_400": {"steps": 400, **WIDE},
    # widths at the demo's loss (a quarter and four times its FLOPs per step)
    "eps_minsnr_narrow_800": {"steps": 800, "loss_weighting": "min_snr", **NARROW},
    "eps_minsnr_narrow_1600": {"steps": 1600, "loss_weighting": "min_snr", **NARROW},
    "eps_minsnr_narrow_3200": {"steps": 3200, "loss_weighting": "min_snr", **NARROW},
    "eps_minsnr_wide_400": {"steps": 400, "loss_weighting": "min_snr", **WIDE},
    # the demo's net on 2x2 pixel blocks (space to depth): a quarter of its FLOPs a step
    "eps_minsnr_p2_800": {"steps": 800, "loss_weighting": "min_snr", "patch_size": 2},
    "eps_minsnr_p2_1600": {"steps": 1600, "loss_weighting": "min_snr", "patch_size": 2},
    "eps_minsnr_p2_3200": {"steps": 3200, "loss_weighting": "min_snr", "patch_size": 2},
    # bf16 autocast (AMX / AVX512-BF16 CPUs): more steps in the same CPU time
    "eps_bf16_800": {"steps": 800, "cpu_bf16": True},
    "eps_bf16_1200": {"steps": 1200, "cpu_bf16": True},
    "eps_minsnr_bf16_800": {"steps": 800, "cpu_bf16": True, "loss_weighting": "min_snr"},
    "eps_minsnr_bf16_1200": {"steps": 1200, "cpu_bf16": True, "loss_weighting": "min_snr"},
    "eps_minsnr_bf16_1600": {"steps": 1600, "cpu_bf16": True, "loss_weighting": "min_snr"},
}


def run_paths(config: dict, garment: str) -> dict[str, Path]:
    results = REPO / "results" / config["run"]
    return {"layout": results / "uv" / garment / "layout.safetensors",
            "maps": results / "uv" / garment / "maps.npy",
            "splits": results / "splits" / f"{garment}.parquet",
            "normalized": results / "normalized" / garment,
            "scans": results / "scans" / garment / "validation.npz",
            "coarse": results / "coarse" / "synorim" / garment / "validation.npz"}


def registration_settings(config: dict) -> RegistrationSettings:
    from clothreg.registration.settings import RegistrationSettings

    block = config["registration"]
    return RegistrationSettings.from_dict({**block["defaults"], **block["variants"]["ours"]})


def train_recipe(config: dict, paths: dict[str, Path], overrides: dict,
                 folder: Path) -> tuple[DiffusionPrior, float, float]:
    """Train one recipe (or load it from ``folder``, a prior folder of an earlier run)."""
    from clothreg.atomic import save_json
    from clothreg.io.read import load_maps
    from clothreg.prior.model import load_prior, save_prior
    from clothreg.prior.settings import PriorSettings
    from clothreg.prior.train import train
    from clothreg.uv.layout import UVLayout

    settings = PriorSettings.from_dict({**config.get("prior", {}), **overrides})
    torch.set_num_threads(settings.threads)
    layout = UVLayout.load(paths["layout"])
    if not (folder / "study.json").is_file():
        maps = load_maps(paths["maps"], layout.resolution)
        start = time.process_time()
        result = train(maps, layout.mask, settings, int(config["seed"]), progress=False)
        seconds = time.process_time() - start
        unet = result.ema_unet(settings, layout.resolution)
        layout.save(folder / "layout.safetensors")
        save_prior(folder, unet, settings, layout.resolution, result.fingerprint)
        save_json(folder / "study.json", {"train_cpu_s": seconds,
                                          "final_loss": float(np.mean(result.losses[-20:]))})
    trained = json.loads((folder / "study.json").read_text())
    prior = load_prior(folder, layout=layout).requires_grad_(False)
    return prior, trained["train_cpu_s"], trained["final_loss"]


def score(prior: DiffusionPrior, config: dict, paths: dict[str, Path],
          per_split: int) -> list[dict]:
    from clothreg.dataset import load_garment
    from clothreg.evaluation import load_result
    from clothreg.metrics import frame_metrics
    from clothreg.registration.floors import prior_floor
    from clothreg.registration.pipeline import register_frames
    from clothreg.registration.tune import validation_sets
    from clothreg.scans import load_scans
    from clothreg.splits import load_splits

    settings = registration_settings(config)
    truth = load_garment(paths["normalized"])
    scans = load_scans(paths["scans"])
    frames, targets, _ = load_result(paths["coarse"])
    coarse = dict(zip(frames.tolist(), targets, strict=True))
    rows = []
    for split, chosen in validation_sets(load_splits(paths["splits"]), per_split,
                                         scans.frames).items():
        gt = np.asarray(truth.vertices[chosen], np.float32)
        rows_of = [scans.row(f) for f in chosen]
        floor = prior_floor(prior, chosen, gt, settings, int(config["seed"]))
        ours, _ = register_frames(prior, chosen, scans.points[rows_of], scans.normals[rows_of],
                                  np.stack([coarse[int(f)] for f in chosen]), settings,
                                  int(config["seed"]), progress=False)
        for name, vertices in (("prior_floor", floor), ("ours", ours)):
            metrics = [frame_metrics(v.astype(np.float64), g.astype(np.float64),
                                     truth.template.faces) for v, g in zip(vertices, gt,
                                                                           strict=True)]
            rows.append({"split": split, "measure": name,
                         **{k: float(np.mean([m[k] for m in metrics]))
                            for k in ("E_v", "E_pt", "E_ps")}})
    return rows


def run_recipes(config: dict, garment: str, names: list[str], per_split: int) -> None:
    out = OUT / garment
    out.mkdir(parents=True, exist_ok=True)
    paths = run_paths(config, garment)
    missing = [str(p) for p in paths.values() if not p.exists()]
    if missing:
        sys.exit(f"prior_study: run the workflow first; missing {missing[0]}")
    for name in names:
        target = out / f"{name}.json"
        if target.exists():
            continue
        models = REPO / "results" / config["run"] / "prior_study" / garment / name
        prior, seconds, loss = train_recipe(config, paths, RECIPES[name], models)
        rows = [{"recipe": name, "train_cpu_s": seconds, "final_loss": loss, **row}
                for row in score(prior, config, paths, per_split)]
        target.write_text(json.dumps(rows, indent=1))
        print(json.dumps(rows), flush=True)


def report(garment: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from clothreg.atomic import atomic_path, save_text

    out = OUT / garment
    table = pd.DataFrame([r for p in sorted(out.glob("*.json")) for r in json.loads(p.read_text())])
    pivot = table.pivot_table(index=["recipe", "train_cpu_s"], columns=["measure", "split"],
                              values="E_v").reset_index().sort_values("train_cpu_s")
    lines = ["| recipe | train CPU (s) | " + " | ".join(
        f"{m} {s.removeprefix('validation_')[:3]}." for m, s in pivot.columns[2:]) + " |",
        "|---|---:|" + "---:|" * (len(pivot.columns) - 2)]
    for row in pivot.itertuples(index=False):
        lines.append(f"| {row[0]} | {row[1]:.0f} | "
                     + " | ".join(f"{v:.2f}" for v in row[2:]) + " |")
    save_text(out / "study.md", "\n".join(lines) + "\n")
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=False)
    for ax, measure in zip(axes, ("prior_floor", "ours"), strict=True):
        rows = table[table["measure"] == measure]
        for split, marker in (("validation_interpolation", "o"),
                              ("validation_extrapolation", "^")):
            part = rows[rows["split"] == split]
            ax.scatter(part["train_cpu_s"] / 60, part["E_v"], marker=marker, label=split)
            for r in part.itertuples():
                ax.annotate(r.recipe, (r.train_cpu_s / 60, r.E_v), fontsize=6)
        ax.set(title=f"{garment}: {measure}", xlabel="training CPU time (min)",
               ylabel="validation E_v (mm)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(out / "study.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    print((out / "study.md").read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="config/config.yaml")
    parser.add_argument("--garment", default="tshirt1")
    parser.add_argument("--recipes", nargs="*", default=[], choices=sorted(RECIPES))
    parser.add_argument("--per-split", type=int, default=8, help="validation frames per split")
    parser.add_argument("--report", action="store_true")
    args = parser.parse_args()
    sys.path.insert(0, str(REPO / "src"))
    config = yaml.safe_load((REPO / args.config).read_text())
    if args.recipes:
        run_recipes(config, args.garment, args.recipes, args.per_split)
    if args.report:
        report(args.garment)


if __name__ == "__main__":
    main()
