# clothreg: wrinkle-accurate cloth registration with a diffusion shape prior.
# Run `make run` (demo config) or `snakemake --cores all --configfile config/<name>.yaml`.
import sys
from pathlib import Path

from snakemake.exceptions import WorkflowError
from snakemake.utils import min_version

min_version("9.0")


# The demo config is the default; a --configfile replaces it instead of being merged
# into it (a merge would add the demo's garments to every other run).
if not workflow.overwrite_configfiles:

    configfile: "config/config.yaml"


# The schema (one line naming the key, not Snakemake's dump of the schema), its defaults,
# and the checks across keys that a schema cannot express (tau <= sample_steps, offset <
# stride), by the package's own code from this checkout, as every job imports it.
sys.path.insert(0, str(Path(workflow.basedir) / "src"))
from clothreg.config import validate_config
from clothreg.errors import ConfigError
from clothreg.gpus import gpus_here

CONFIG_FILES = ", ".join(str(f) for f in workflow.overwrite_configfiles) or "config/config.yaml"
try:
    validate_config(config, Path(workflow.basedir) / "workflow/schemas/config.schema.yaml")
except ConfigError as exc:
    raise WorkflowError(f"{CONFIG_FILES}: invalid config: {exc}") from None
try:
    gpus_here()  # the GPUs the rules' `gpu` resources count on (CLOTHREG_GPUS or nvidia-smi)
except ConfigError as exc:
    raise WorkflowError(str(exc)) from None


include: "workflow/rules/common.smk"


# The report's front page: what was run and where its results are.
report: "workflow/report/workflow.rst"


# Rules that only write a table from small files or list a folder run where Snakemake
# runs, never as cluster jobs.
localrules:
    all,
    aggregate,
    aggregate_table,
    error_plot,
    floors_table,
    splits_table,
    tune_summary,
    user_scans_list,
    user_scans_table,


rule all:
    input:
        all_targets,
    default_target: True


# Before any job: a folder output holding a file of yours stops the run (keep_users_files).
onstart:
    keep_users_files()


# With mlflow.live: false the jobs spool their MLflow runs; the workflow's end writes them.
onsuccess:
    flush_tracking()


onerror:
    flush_tracking()


include: "workflow/rules/data.smk"
include: "workflow/rules/normalize.smk"
include: "workflow/rules/prior.smk"
include: "workflow/rules/splits.smk"
include: "workflow/rules/scans.smk"
include: "workflow/rules/simulate.smk"
include: "workflow/rules/uv.smk"
include: "workflow/rules/registration.smk"
include: "workflow/rules/coarse.smk"
include: "workflow/rules/baselines.smk"
include: "workflow/rules/floors.smk"
include: "workflow/rules/tune.smk"
include: "workflow/rules/experiments.smk"
include: "workflow/rules/bundle.smk"
