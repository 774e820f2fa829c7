# Shared constants and input functions of every stage.
import json
import math
import os
import shlex
from pathlib import Path

import pandas as pd
from snakemake.io import is_flagged
from snakemake.logging import logger

from clothreg.atomic import unrecorded_files
from clothreg.coarse.settings import INFER_KEYS, SIMPLE_METHOD_KEYS
from clothreg.config import (capture_garments, garment_subjects, job_block, run_garments,
                             training_capture_garments)
from clothreg.errors import ConfigError, InputError
from clothreg.experiments import FOLD_MARK, STUDIES, fold_garment, parse_fold
from clothreg.gpus import gpus_for
from clothreg.ingest import list_frame_files
from clothreg.methods import (BASELINE_MODELS, COARSE_METHODS, NOISE_PATTERN, SCAN_SET_MARK,
                             baseline_keys, name_pattern, on_scans, resolve, table_rows)
from clothreg.prior.settings import QUALITY_KEYS
from clothreg.scans.settings import NOISE_KEYS
from clothreg.splits import TEST_SPLITS, fold_splits
from clothreg.tracking_spool import SPOOL_ENV, pending_records
from clothreg.uv.settings import PREVIEW_KEYS

RUN = config["run"]
RESULTS = f"results/{RUN}"
REPORTS = f"reports/{RUN}"
LOGS = f"{RESULTS}/logs"
# The garments trained and evaluated; a garment named by another's test_frames or
# train_frames is only that garment's test set or training data (its frames join the
# other's normalized data, normalize.smk).
GARMENTS = run_garments(config)
TEST_CAPTURES = capture_garments(config)
TRAINING_CAPTURES = training_capture_garments(config)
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
# mlflow.live: false: jobs spool their runs here; the workflow's end writes them
# (flush_tracking, called by the Snakefile's onsuccess/onerror).
MLFLOW_SPOOL = str(Path(RESULTS, "mlflow_spool").resolve())
if not config["mlflow"]["live"]:
    _exports[SPOOL_ENV] = MLFLOW_SPOOL


def _shell_word(value):
    """A value as one shell word, with its braces doubled: Snakemake formats the prefix."""
    return shlex.quote(str(value)).replace("{", "{{").replace("}", "}}")


shell.prefix(
    "set -euo pipefail; "
    + f'export PYTHONPATH={_shell_word(SRC)}"${{{{PYTHONPATH:+:$PYTHONPATH}}}}"; '
    + " ".join(f"export {k}={_shell_word(v)};" for k, v in _exports.items())
    + " "
)

def flush_tracking():
    """Write the runs the jobs spooled into the MLflow store (the Snakefile's onsuccess and
    onerror). A store that refuses them leaves them spooled, said in one line."""
    if not pending_records(Path(MLFLOW_SPOOL)):
        return
    try:
        shell(f"python -m clothreg flush-tracking --spool {_shell_word(MLFLOW_SPOOL)}")
    except Exception:  # the command printed its one-line reason
        logger.warning(f"MLflow: the finished jobs' runs stay in {MLFLOW_SPOOL}; "
                       f"`clothreg flush-tracking --spool {MLFLOW_SPOOL}` writes them")


def keep_users_files():
    """Snakemake deletes a job's outputs before it runs the job, a folder whole: one that
    holds a file clothreg did not write there (your notes) stops the run first, in one
    line, instead (the Snakefile's onstart). Jobs a checkpoint adds later are not seen."""
    for job in workflow.dag.needrun_jobs():
        for path in job.output:
            if is_flagged(path, "directory") and os.path.isdir(path):
                foreign = unrecorded_files(path)
                if foreign:
                    more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
                    raise WorkflowError(f"{path}: holds {foreign[0]}{more}, which clothreg "
                                        f"did not write, and rule {job.rule} would replace "
                                        "it: move it out of the folder, then run again")


# Files of a garment folder in the dataset format (see README, "Dataset format").
DATASET_FILES = ("template.obj", "vertices.npy", "frames.parquet", "meta.json")


def dataset_files(folder):
    return {Path(name).stem: f"{folder}/{name}" for name in DATASET_FILES}


# normalize's linked garments: (input prefix, CLI option, garment -> linked garment)
LINKED_FRAMES = (("capture", "--capture", TEST_CAPTURES),
                 ("training", "--train-frames", TRAINING_CAPTURES))


def normalize_inputs(wildcards):
    """A garment's dataset, and those of its test_frames and train_frames garments."""
    inputs = dataset_files(f"{RESULTS}/data/{wildcards.garment}")
    for prefix, _, linked in LINKED_FRAMES:
        if wildcards.garment in linked:
            inputs |= {f"{prefix}_{k}": v for k, v in
                       dataset_files(f"{RESULTS}/data/{linked[wildcards.garment]}").items()}
    return inputs


def linked_frames_option(wildcards):
    """normalize's options naming the garment's test_frames and train_frames folders."""
    return " ".join(f"{option} {RESULTS}/data/{linked[wildcards.garment]}"
                    for _, option, linked in LINKED_FRAMES if wildcards.garment in linked)


def normalized_folder(wildcards):
    """A garment's normalized frames; a cross-subject fold (<garment>-fold<k>) reads its
    garment's: a fold differs from its garment only in its split table."""
    return f"{RESULTS}/normalized/{parse_fold(wildcards.garment)[0]}"


def normalized_files(wildcards):
    return dataset_files(normalized_folder(wildcards))


def garments_with_source(source):
    """Every dataset of that source, test-frame garments included."""
    return sorted(g for g, spec in config["garments"].items() if spec["source"] == source)


def settings_json(block):
    """A job's part of a config block (job_block) as its one `--settings` JSON (shell-quoted
    by `{...:q}`), never with `threads`, which reaches it as --threads."""
    return json.dumps(job_block(block), sort_keys=True)


def wildcard_choice(names):
    """A regex matching exactly the given names (never matching when empty)."""
    return "|".join(names) if names else "(?!x)x"


def garment_config(wildcards):
    return config["garments"][wildcards.garment]


def require_file(garment: str, key: str = "template") -> None:
    """A garment's ``template`` (or an ingested one's frames ``table``), if it names one,
    exists: else the run stops at its start, in one line naming the file."""
    path = config["garments"][garment].get(key)
    if path and not Path(path).is_file():
        raise WorkflowError(f"invalid config: garments/{garment}/{key}: {path}: "
                            f"no such file (relative to {Path.cwd()})")


def require_user_scans(garment: str) -> str:
    """A garment's folder (or file) of scans to register, which must exist at the start
    unless a rule makes it (a path in the results folder, as the smoke run's)."""
    scans = config["user_scans"][garment]
    made_here = Path(scans).resolve().is_relative_to(Path(RESULTS).resolve())
    if not made_here and not Path(scans).exists():
        raise WorkflowError(f"invalid config: user_scans/{garment}: {scans}: no such scan "
                            f"folder or file (relative to {Path.cwd()})")
    return scans


def listed_frames(garment: str) -> list[str]:
    """An ingested garment's frame files; a missing or empty folder or template stops the
    run at its start, in one line naming it."""
    settings = config["garments"][garment]
    require_file(garment, "template")
    require_file(garment, "table")
    try:
        files = list_frame_files(settings["frames"], settings.get("files"), settings["template"])
    except InputError as error:
        raise WorkflowError(f"invalid config: garments/{garment}/frames: {error}") from None
    return [str(path) for path in files]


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


# The rendering reads the scans block without its noise levels, and a noisy set only
# its own level (a wildcard): a level added or changed reruns that noisy set and what
# reads it, not every garment's scans and the whole chain after them.
SCAN_RENDER = job_block(config["scans"], leave_out=NOISE_KEYS)
SCAN_NOISE = {**SCAN_RENDER, "noise": {"reestimate_normals":
                                       config["scans"]["noise"]["reestimate_normals"]}}


# The UV bake reads the uv block without `previews`, which only preview_uv reads (its -n).
UV_BAKE = job_block(config["uv"], leave_out=PREVIEW_KEYS)


def scan_set(garment, variant="test"):
    """Path of a garment's scan set: "test", "train" or a noisy "test_<variant>"."""
    return f"{RESULTS}/scans/{garment}/{variant}.npz"


# The scan sets a method's results are named by (coarse/ and baselines/ files), and the
# optional "@<noise>" of a method name that puts it on a noisy one (clothreg.methods).
TEST_SCAN_SETS = rf"test(_{NOISE_PATTERN})?"
ON_NOISY_SCANS = rf"({SCAN_SET_MARK}{NOISE_PATTERN})?"


# --- registration and evaluation (registration.smk) --------------------------------
REG = f"{RESULTS}/registration/{{method}}/{{garment}}"
VARIANTS = config["registration"]["variants"]
EVALUATED = config["evaluation"]["methods"]


def variant_settings(method):
    """A registration variant's settings (of ``ours`` for ``ours@gaussian_2``)."""
    variant = method.partition(SCAN_SET_MARK)[0]
    return {**config["registration"]["defaults"], **VARIANTS[variant]}


VARIANT_SETTINGS = {name: variant_settings(name) for name in VARIANTS}

# The priors: the prior block's, and one per prior_variants entry (its keys overridden).
PRIOR_VARIANTS = config["prior_variants"]
PRIOR_NAMES = ["prior", *PRIOR_VARIANTS]


def prior_block(name):
    return {**config["prior"], **PRIOR_VARIANTS.get(name, {})}


def prior_training_block(name):
    """A prior's block as train_prior reads it: without quality_samples, which only
    prior_quality reads (its -n), so that more quality samples rerun that report only, not
    the prior's training and every registration after it."""
    return job_block(prior_block(name), leave_out=QUALITY_KEYS)


def prior_folder(method, garment):
    """The prior a registration variant samples (models/<garment>/<prior>)."""
    return f"{RESULTS}/models/{garment}/{variant_settings(method).get('prior', 'prior')}"


def method_of(name, where="method"):
    """A method name as the package reads it (clothreg.methods), given this run's variants."""
    return resolve(name, VARIANT_SETTINGS, where=where)


# Every method name the config gives resolves, or the run stops at its start.
try:
    for _name in VARIANTS:
        method_of(_name)
    for _name in EVALUATED:
        method_of(_name, where="evaluation/methods")
except ConfigError as exc:
    raise WorkflowError(f"invalid config: {exc}") from None


def variant_inputs(wildcards):
    method = method_of(wildcards.method)
    if method.coarse is None:
        return {}
    return {"coarse": f"{RESULTS}/coarse/{method.coarse}/{wildcards.garment}/{method.scans}.npz"}


def method_scans(wildcards):
    """The scan set a registration variant registers (test, or a noisy test_<noise>)."""
    return scan_set(wildcards.garment, method_of(wildcards.method).scans)


def test_frame_count(garment):
    """The test frames of a garment's split table, or of a fold's (both after the splits
    checkpoint of the garment)."""
    base, fold = parse_fold(garment)
    outputs = checkpoints.splits.get(garment=base).output
    if fold is None:
        table = pd.read_parquet(outputs.splits, columns=["split"])
    else:
        table = fold_splits(pd.read_parquet(outputs.cross), fold)
    return int(table["split"].isin(TEST_SPLITS).sum())


def registration_shards(method, garment):
    """Shard files of a variant; their number follows the test split (a checkpoint)."""
    count = test_frame_count(garment)
    shards = max(1, math.ceil(count / config["registration"]["frames_per_job"]))
    return expand(f"{RESULTS}/registration/{method}/{garment}/shard_{{shard}}.npz",
                  shard=range(shards))


def results_of(method, garment):
    """The result files of any evaluated method (coarse, registration variant, baseline)."""
    spec = method_of(method)
    if spec.kind == "ours":
        return registration_shards(method, garment)
    folder = "coarse" if spec.kind == "coarse" else "baselines"
    return [f"{RESULTS}/{folder}/{spec.bare}/{garment}/{spec.scans}.npz"]


def model_of(method):
    """The trained model a method needs (models/<garment>/<model>/), or None."""
    return method_of(method).model


def method_results(wildcards):
    return results_of(wildcards.method, wildcards.garment)


# --- baselines of Table 2 / Table 4 (baselines.smk) ------------------------------
BASELINES = config["baselines"]


def baseline_settings(solver):
    """The baselines block of a model's training or a method's run (by its solver)."""
    return settings_json(job_block(BASELINES, only=baseline_keys(solver)))


def baseline_gpus(model):
    """PCA is numpy only; the refinements, the VAE and 3D-CODED run on baselines.device."""
    return 0 if model == "pca" else gpus_for(BASELINES.get("device", "auto"))


def baseline_training_inputs(wildcards):
    if wildcards.model == "vae":
        return {"layout": f"{RESULTS}/uv/{wildcards.garment}/layout.safetensors",
                "maps": f"{RESULTS}/uv/{wildcards.garment}/maps.npy"}
    if wildcards.model == "3dcoded":
        return {"scans": f"{RESULTS}/scans/{wildcards.garment}/train.npz"}
    return {}


def baseline_run_inputs(wildcards):
    inputs = {}
    method = method_of(wildcards.method)
    if method.model:
        inputs["model"] = f"{RESULTS}/models/{wildcards.garment}/{method.model}/model.safetensors"
    if method.coarse:
        inputs["coarse"] = (f"{RESULTS}/coarse/{method.coarse}/{wildcards.garment}/"
                            f"{wildcards.scanset}.npz")
    return inputs


def table_methods(table):
    return table_rows(table, VARIANTS)


def table_garments(table):
    """Table 2 is every garment's; Table 4 (sparse keypoints), like the paper's, is on the
    studies' garments (experiments.garments: T-shirt 1)."""
    return STUDY_GARMENTS if table == "table4" else GARMENTS


# --- the studies beside Table 2 (experiments.smk) ----------------------------------
EXPERIMENTS = config["experiments"]
STUDY_GARMENTS = EXPERIMENTS["garments"] or GARMENTS
STUDY_NAMES = list(STUDIES)


# The cross-subject study's folds: a fold of garment g is the garment g-fold<k> (a
# garment's name has no '-'), trained on every subject but the k-th and tested on it. The
# rules that train, scan, register and evaluate run on folds as on garments.
CROSS_SUBJECT_GARMENTS = STUDY_GARMENTS if EXPERIMENTS["cross_subject"] else []


def simulated_subjects(garment):
    """A simulated garment's subjects (its own, else the config's); None for an ingested one."""
    if config["garments"][garment]["source"] != "simulate":
        return None
    return sorted(set(garment_subjects(config, garment)))


def simulation_settings(garment):
    """The simulation block of a garment: its own subjects where it lists them."""
    block = config.get("simulation", {})
    if "subjects" in config["garments"][garment]:
        block = {**block, "subjects": garment_subjects(config, garment)}
    return settings_json(block)


def garment_folds(garment):
    """The fold garments of a garment, one per subject (a simulated garment's are checked
    with the config, an ingested garment's are known once it is split: a checkpoint)."""
    subjects = simulated_subjects(garment)
    if subjects is None:
        cross = checkpoints.splits.get(garment=garment).output.cross
        count = pd.read_parquet(cross, columns=["fold"])["fold"].nunique()
        if count < 2:
            raise WorkflowError(f"experiments/cross_subject: {garment} has one subject in "
                                f"{cross} (its frames' subject column); the cross-subject "
                                "study needs at least 2")
    else:
        count = len(subjects)
    return [fold_garment(garment, k) for k in range(count)]


FOLD_GARMENTS = "|".join(f"{g}{FOLD_MARK}[0-9]+" for g in CROSS_SUBJECT_GARMENTS)
# The garments of the rules that train, scan, register and evaluate: the run's and the folds.
MODEL_GARMENTS = "|".join(filter(None, [wildcard_choice(GARMENTS), FOLD_GARMENTS]))


def study_methods(study):
    """A study's metrics rows: noise puts each method on the clean and every noisy set."""
    if study == "noise":
        return [on_scans(m, noise) for m in EXPERIMENTS["noise"]
                for noise in [None, *SCAN_NOISE_VARIANTS]]
    return list(EXPERIMENTS[study])


def study_registration(wildcards):
    """The registration block as a study's table reads it: the defaults and the variants
    among its rows (their tau, stitch or prior), so that a change of another variant
    reruns none of the studies."""
    block = config["registration"]
    rows = set(EXPERIMENTS[wildcards.study])
    return settings_json({"defaults": block["defaults"],
                          "variants": {name: keys for name, keys in block["variants"].items()
                                       if name in rows}})


def study_tables(wildcards):
    """The per-method metrics of a study's rows on its garments."""
    study = wildcards.study
    if not EXPERIMENTS[study] or (study == "noise" and not SCAN_NOISE_VARIANTS):
        needs = " and scans/noise levels" if study == "noise" else ""
        raise WorkflowError(f"the {study} target: this config names no rows "
                            f"(experiments/{study}{needs})")
    garments = study_garments(study)
    return expand(f"{RESULTS}/metrics/{{method}}/{{garment}}.parquet",
                  method=study_methods(study), garment=garments)


def study_garments(study):
    """The garments of a study's rows: for cross_subject, the folds of each."""
    if study != "cross_subject":
        return STUDY_GARMENTS
    return [fold for g in CROSS_SUBJECT_GARMENTS for fold in garment_folds(g)]


def study_splits(wildcards):
    """The folds' split tables, which name their held-out subjects (cross_subject)."""
    if wildcards.study != "cross_subject":
        return []
    return [f"{RESULTS}/splits/{fold}.parquet" for fold in study_garments("cross_subject")]


def study_shards(wildcards):
    """The seams study's registration shards, which carry the seam gaps."""
    if wildcards.study != "seams":
        return []
    return [f for m in study_methods("seams") for g in STUDY_GARMENTS
            for f in registration_shards(m, g)]


# Every row of a study names a method the run can make; a registration variant where the
# study varies a registration setting.
try:
    for _study in STUDY_NAMES:
        for _name in study_methods(_study):
            resolve(_name, VARIANT_SETTINGS,
                    kind=None if _study in ("noise", "cross_subject") else "ours",
                    where=f"experiments/{_study}")
except ConfigError as exc:
    raise WorkflowError(f"invalid config: {exc}") from None


# Studies whose effect is seen rather than read (wrinkles, open seams): their rows are
# also rendered beside the ground truth, per garment.
RENDERED_STUDIES = ("prediction", "seams")


def study_target(study):
    renders = [f"{RESULTS}/figures/{study}_{garment}_renders.png"
               for garment in STUDY_GARMENTS] if study in RENDERED_STUDIES else []
    return [f"{RESULTS}/metrics/{study}.md", f"{RESULTS}/figures/{study}.png", *renders]


def study_results(wildcards):
    return [f for m in study_methods(wildcards.study) for f in results_of(m, wildcards.garment)]


def study_frames_table(wildcards):
    """The frames to render: the first row's test frames (every row has the same)."""
    return f"{RESULTS}/metrics/{study_methods(wildcards.study)[0]}/{wildcards.garment}.parquet"


# --- coarse registration (coarse.smk) ------------------------------------------------
SYNORIM = config["synorim"]
# Training reads the block without its test-time keys, so that changing SyNoRiM's test
# passes or iterations reruns inference only, not the training.
SYNORIM_TRAINING = job_block(SYNORIM, leave_out=INFER_KEYS)


def coarse_settings(method):
    """The `synorim` keys a coarse method's inference reads (SyNoRiM: the whole block)."""
    return job_block(SYNORIM, only=SIMPLE_METHOD_KEYS.get(method))


def coarse_gpus(method):
    """SyNoRiM runs on synorim.device; the mean shape and ICP are numpy only."""
    return gpus_for(SYNORIM.get("device", "auto")) if method == "synorim" else 0


def coarse_model(wildcards):
    model = model_of(wildcards.method)
    if model is None:
        return {}
    return {"model": f"{RESULTS}/models/{wildcards.garment}/{model}/model.safetensors"}


# --- garment bundles and a user's scans (bundle.smk) -------------------------------
USER_SCANS = {garment: require_user_scans(garment) for garment in config["user_scans"]}
BUNDLE = f"{RESULTS}/bundles/{{garment}}.clothreg"


def user_scan_shards(wildcards):
    listing = checkpoints.user_scans_list.get(garment=wildcards.garment).output[0]
    count = len(Path(listing).read_text().splitlines())
    shards = max(1, math.ceil(count / config["registration"]["frames_per_job"]))
    return expand(f"{RESULTS}/user_scans/{wildcards.garment}/shard_{{shard}}",
                  shard=range(shards))
