# Shared constants and input functions of every stage.
import os
from pathlib import Path

RUN = config["run"]
RESULTS = f"results/{RUN}"
REPORTS = f"reports/{RUN}"
LOGS = f"{RESULTS}/logs"
GARMENTS = sorted(config["garments"])
SRC = str(Path(workflow.basedir) / "src")
# Rules call the package through its CLI, from src/, in whatever env runs the job.
CLOTHREG = "python -m clothreg"

# Every job (local or on SLURM) inherits these: run name and tracking store.
os.environ["CLOTHREG_RUN"] = RUN
os.environ["CLOTHREG_RESULTS"] = str(Path(RESULTS).resolve())
if config["mlflow"]["tracking_uri"]:
    os.environ["MLFLOW_TRACKING_URI"] = config["mlflow"]["tracking_uri"]
os.environ["PYTHONPATH"] = os.pathsep.join(
    p for p in (SRC, os.environ.get("PYTHONPATH", "")) if p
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
