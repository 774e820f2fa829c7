# clothreg: wrinkle-accurate cloth registration with a diffusion shape prior.
# Run `make run` (demo config) or `snakemake --cores all --configfile config/<name>.yaml`.
from snakemake.utils import min_version, validate

min_version("9.0")


# The demo config is the default; a --configfile replaces it instead of being merged
# into it (a merge would add the demo's garments to every other run).
if not workflow.overwrite_configfiles:

    configfile: "config/config.yaml"


validate(config, "workflow/schemas/config.schema.yaml")


include: "workflow/rules/common.smk"


localrules:
    all,


rule all:
    input:
        all_targets,
    default_target: True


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
