# The paper's studies beside Table 2, one target each: `snakemake noise`, `table3`,
# `seams`, `prediction` (config `experiments`). Their rows are the existing rules' wildcards: a noisy
# scan set is a method name `<method>@<noise>` (clothreg.methods), a tau or a stitching
# variant a registration variant; every row is evaluated by rule evaluate.
rule study_table:
    input:
        tables=study_tables,
        results=study_shards,
    output:
        table=f"{RESULTS}/metrics/{{study}}.parquet",
        markdown=report(f"{RESULTS}/metrics/{{study}}.md", caption="../report/experiments.rst",
                        category="Experiments", subcategory="{study}"),
        plot=report(f"{RESULTS}/figures/{{study}}.png", caption="../report/experiments.rst",
                    category="Experiments", subcategory="{study}"),
    params:
        settings=settings_json(config["registration"]),
    wildcard_constraints:
        study=wildcard_choice(STUDY_NAMES),
    log:
        f"{LOGS}/experiments/{{study}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/experiments/{{study}}.tsv",
    conda:
        "../../envs/core.yaml"
    shell:
        "python -m clothreg study --study {wildcards.study} --tables {input.tables} "
        "--results {input.results} --settings {params.settings:q} --out {output.table} "
        "--out-md {output.markdown} --plot {output.plot} > {log} 2>&1"


localrules:
    study_table,
    noise,
    table3,
    seams,
    prediction,


rule noise:
    input:
        study_target("noise"),
    default_target: False


rule table3:
    input:
        study_target("table3"),
    default_target: False


rule seams:
    input:
        study_target("seams"),
    default_target: False


rule prediction:
    input:
        study_target("prediction"),
    default_target: False


if EXPERIMENTS["in_all"]:
    FINAL_TARGETS.extend(f for study in STUDY_NAMES for f in study_target(study))
