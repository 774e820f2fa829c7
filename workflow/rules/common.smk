# Shared constants and input functions of every stage.
from pathlib import Path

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
