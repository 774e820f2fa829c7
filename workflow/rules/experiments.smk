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


rule study_renders:
    input:
        results=study_results,
        table=study_frames_table,
        scans=f"{RESULTS}/scans/{{garment}}/test.npz",
        **dataset_files(f"{RESULTS}/normalized/{{garment}}"),
    output:
        report(f"{RESULTS}/figures/{{study}}_{{garment}}_renders.png",
               caption="../report/experiments.rst", category="Experiments",
               subcategory="{study}"),
    params:
        normalized=lambda wc: f"{RESULTS}/normalized/{wc.garment}",
        per_split=config["evaluation"]["figure_frames"],
    wildcard_constraints:
        study=wildcard_choice(list(RENDERED_STUDIES)),
        garment=wildcard_choice(STUDY_GARMENTS),
    log:
        f"{LOGS}/experiments/{{study}}_{{garment}}_renders.log",
    benchmark:
        f"{RESULTS}/benchmarks/experiments/{{study}}_{{garment}}_renders.tsv",
    conda:
        "../../envs/core.yaml"
    shell:
        "python -m clothreg figures --frames-table {input.table} --garment {wildcards.garment} "
        "--normalized {params.normalized} --scans {input.scans} --results {input.results} "
        "--per-split {params.per_split} --renders {output} > {log} 2>&1"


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
