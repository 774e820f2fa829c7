# Shared constants and input functions of every stage.
import json
import math
import os
from pathlib import Path

import pandas as pd

RUN = config["run"]
RESULTS = f"results/{RUN}"
REPORTS = f"reports/{RUN}"
LOGS = f"{RESULTS}/logs"
GARMENTS = sorted(config["garments"])
SRC = str(Path(workflow.basedir) / "src")
# Rules call the package through its CLI, from src/, in whatever env runs the job.
CLOTHREG = "python -m clothreg"

# Every job (local or on SLURM) runs with the package source on PYTHONPATH and knows
# its run name and tracking store (see clothreg.tracking).
_exports = {
    "PYTHONPATH": f"{SRC}:${{{{PYTHONPATH:-}}}}",  # braces doubled for shell formatting
    "CLOTHREG_RUN": RUN,
    "CLOTHREG_RESULTS": str(Path(RESULTS).resolve()),
}
if config["mlflow"]["tracking_uri"]:
    _exports["MLFLOW_TRACKING_URI"] = config["mlflow"]["tracking_uri"]
shell.prefix(
    "set -euo pipefail; " + " ".join(f'export {k}="{v}";' for k, v in _exports.items()) + " "
)

# Files of a garment folder in the dataset format (see README, "Dataset format").
DATASET_FILES = ("template.obj", "vertices.npy", "frames.parquet", "meta.json")


def dataset_files(folder):
    return {Path(name).stem: f"{folder}/{name}" for name in DATASET_FILES}


def garments_with_source(source):
    return [g for g in GARMENTS if config["garments"][g]["source"] == source]


def wildcard_choice(names):
    """A regex matching exactly the given names (never matching when empty)."""
    return "|".join(names) if names else "(?!x)x"


def garment_config(wildcards):
    return config["garments"][wildcards.garment]


# Each stage appends the outputs that `snakemake` (rule all) should build.
FINAL_TARGETS = []

# Baseline stages register `name -> function(garment) -> [result .npz files]` so that the
# evaluation scores them like every other method (see registration.smk).
BASELINE_RESULTS = {}


def all_targets(wildcards):
    return FINAL_TARGETS


# Noisy scan sets of the robustness experiment, as listed in config (scans.noise):
# scans/<garment>/test_<variant>.npz with variant e.g. "gaussian_2" or "laplace_3".
SCAN_NOISE_VARIANTS = [
    f"{kind}_{float(level):g}"
    for kind in ("gaussian", "laplace")
    for level in config["scans"]["noise"][kind]
]


def scan_set(garment, variant="test"):
    """Path of a garment's scan set: "test", "train" or a noisy "test_<variant>"."""
    return f"{RESULTS}/scans/{garment}/{variant}.npz"


# --- registration and evaluation (registration.smk) --------------------------------
REG = f"{RESULTS}/registration/{{method}}/{{garment}}"
COARSE_METHODS = ("mean", "icp", "synorim")
VARIANTS = config["registration"]["variants"]
EVALUATED = config["evaluation"]["methods"]


def variant_settings(method):
    return {**config["registration"]["defaults"], **VARIANTS[method]}


def variant_inputs(wildcards):
    settings = variant_settings(wildcards.method)
    if settings.get("keypoints", 0) > 0:
        return {}
    coarse = settings.get("coarse", "synorim")
    return {"coarse": f"{RESULTS}/coarse/{coarse}/{wildcards.garment}/test.npz"}


def registration_shards(method, garment):
    """Shard files of a variant; their number follows the test split (a checkpoint)."""
    split = checkpoints.splits.get(garment=garment).output.splits
    tests = pd.read_parquet(split, columns=["split"])["split"]
    count = int(tests.isin(["interpolation", "extrapolation"]).sum())
    shards = max(1, math.ceil(count / config["registration"]["frames_per_job"]))
    return expand(f"{RESULTS}/registration/{method}/{garment}/shard_{{shard}}.npz",
                  shard=range(shards))


def results_of(method, garment):
    """The result files of any evaluated method (coarse, registration variant, baseline)."""
    if method in VARIANTS:
        return registration_shards(method, garment)
    if method in COARSE_METHODS:
        return [f"{RESULTS}/coarse/{method}/{garment}/test.npz"]
    if method in BASELINE_RESULTS:
        return BASELINE_RESULTS[method](garment)
    raise ValueError(
        f"evaluation.methods: unknown method {method!r}; known: coarse {COARSE_METHODS}, "
        f"variants {sorted(VARIANTS)}, baselines {sorted(BASELINE_RESULTS)}"
    )


def method_results(wildcards):
    return results_of(wildcards.method, wildcards.garment)
