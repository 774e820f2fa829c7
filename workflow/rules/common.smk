# Shared constants and input functions of every stage.
import json
import math
import os
import shlex
from pathlib import Path

import pandas as pd

RUN = config["run"]
RESULTS = f"results/{RUN}"
REPORTS = f"reports/{RUN}"
LOGS = f"{RESULTS}/logs"
GARMENTS = sorted(config["garments"])
SRC = str(Path(workflow.basedir) / "src")
# Rules call the package through its CLI (`python -m clothreg ...`), from src/ (below).

# Every job (local or on SLURM) runs with the package source on PYTHONPATH and knows
# its run name and tracking store (see clothreg.tracking).
_exports = {
    "CLOTHREG_RUN": RUN,
    "CLOTHREG_RESULTS": str(Path(RESULTS).resolve()),
}
if config["mlflow"]["tracking_uri"]:
    _exports["MLFLOW_TRACKING_URI"] = config["mlflow"]["tracking_uri"]


def _shell_word(value):
    """A value as one shell word, with its braces doubled: Snakemake formats the prefix."""
    return shlex.quote(str(value)).replace("{", "{{").replace("}", "}}")


shell.prefix(
    "set -euo pipefail; "
    + f'export PYTHONPATH={_shell_word(SRC)}"${{{{PYTHONPATH:+:$PYTHONPATH}}}}"; '
    + " ".join(f"export {k}={_shell_word(v)};" for k, v in _exports.items())
    + " "
)

# Files of a garment folder in the dataset format (see README, "Dataset format").
DATASET_FILES = ("template.obj", "vertices.npy", "frames.parquet", "meta.json")


def dataset_files(folder):
    return {Path(name).stem: f"{folder}/{name}" for name in DATASET_FILES}


def garments_with_source(source):
    return [g for g in GARMENTS if config["garments"][g]["source"] == source]


def settings_json(block):
    """A config block as the one `--settings` JSON of a rule (shell-quoted with `:q`)."""
    return json.dumps(block, sort_keys=True)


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


# --- baselines of Table 2 / Table 4 (baselines.smk) ------------------------------
import re

BASELINES = config["baselines"]
BASELINE_SETTINGS = json.dumps(BASELINES, sort_keys=True)
BASELINE_MODELS = ("pca", "vae", "3dcoded")
BASELINE_FIXED = ("lap_reg", "lap_precond", "arap", "pca", "vae", "3dcoded", "3dcoded_opt")
BASELINE_KEYPOINTS = re.compile(r"^(pca|vae)_kp[0-9]+$")
# The rows of the paper's Table 2 and Table 4, for the `table2` and `table4` targets.
TABLE2_METHODS = ["synorim", "lap_reg", "lap_precond", "arap", "3dcoded", "3dcoded_opt", "pca",
                  "vae", "ours"]
TABLE4_METHODS = [f"{m}_kp{n}" for m in ("pca", "vae", "ours") for n in (50, 100, 200)]
TABLE_METHODS = {"table2": TABLE2_METHODS, "table4": TABLE4_METHODS}


def baseline_methods():
    """Every baseline name this run can produce (fixed rows + keypoint variants named in
    the config, plus the paper's N_k = 50, 100, 200)."""
    named = [m for m in EVALUATED if BASELINE_KEYPOINTS.match(m)]
    default = [f"{m}_kp{n}" for m in ("pca", "vae") for n in (50, 100, 200)]
    return list(dict.fromkeys([*BASELINE_FIXED, *default, *named]))


def baseline_model(method):
    if method.startswith("3dcoded"):
        return "3dcoded"
    base = method.split("_kp")[0]
    return base if base in ("pca", "vae") else None


for _method in baseline_methods():
    BASELINE_RESULTS[_method] = (
        lambda garment, m=_method: [f"{RESULTS}/baselines/{m}/{garment}/test.npz"]
    )


def baseline_training_inputs(wildcards):
    if wildcards.model == "vae":
        return {"layout": f"{RESULTS}/uv/{wildcards.garment}/layout.safetensors",
                "maps": f"{RESULTS}/uv/{wildcards.garment}/maps.npy"}
    if wildcards.model == "3dcoded":
        return {"scans": f"{RESULTS}/scans/{wildcards.garment}/train.npz"}
    return {}


def baseline_run_inputs(wildcards):
    inputs = {}
    model = baseline_model(wildcards.method)
    if model:
        inputs["model"] = f"{RESULTS}/models/{wildcards.garment}/{model}/model.safetensors"
    if wildcards.method in ("lap_reg", "lap_precond", "arap", "pca", "vae"):
        inputs["coarse"] = f"{RESULTS}/coarse/synorim/{wildcards.garment}/test.npz"
    return inputs


def table_methods(methods):
    return [m for m in methods if m in VARIANTS or m in COARSE_METHODS or m in BASELINE_RESULTS]


# --- coarse registration (coarse.smk) ------------------------------------------------
SYNORIM = config["synorim"]
COARSE_ALL = ("synorim", "mean", "icp")


def coarse_model(wildcards):
    if wildcards.method != "synorim":
        return {}
    return {"model": f"{RESULTS}/models/{wildcards.garment}/synorim/model.safetensors"}


# --- garment bundles and a user's scans (bundle.smk) -------------------------------
USER_SCANS = config["user_scans"]
BUNDLE = f"{RESULTS}/bundles/{{garment}}.clothreg"


def user_scan_shards(wildcards):
    listing = checkpoints.user_scans_list.get(garment=wildcards.garment).output[0]
    count = len(Path(listing).read_text().splitlines())
    shards = max(1, math.ceil(count / config["registration"]["frames_per_job"]))
    return expand(f"{RESULTS}/user_scans/{wildcards.garment}/shard_{{shard}}",
                  shard=range(shards))
