# The paper's studies beside Table 2, one target each: `snakemake noise`, `table3`,
# `seams`, `prediction`, `cross_subject` (config `experiments`). Their rows are the existing
# rules' wildcards: a noisy scan set is a method name `<method>@<noise>` (clothreg.methods),
# a tau or a stitching variant a registration variant, a cross-subject fold a garment
# `<garment>-fold<k>` (its split table below, its data its garment's); every row is
# evaluated by rule evaluate.
rule fold_splits:
    input:
        folds=lambda wc: f"{RESULTS}/splits/{parse_fold(wc.garment)[0]}_cross_subject.parquet",
    output:
        f"{RESULTS}/splits/{{garment}}.parquet",
    params:
        fold=lambda wc: parse_fold(wc.garment)[1],
    wildcard_constraints:
        garment=FOLD_GARMENTS or wildcard_choice([]),
    log:
        f"{LOGS}/splits/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/splits/{{garment}}.tsv",
    conda:
        "../../envs/core.yaml"
    shell:
        "python -m clothreg fold-splits --folds {input.folds} --fold {params.fold} "
        "--out {output} > {log} 2>&1"


rule study_table:
    input:
        tables=study_tables,
        results=study_shards,
        splits=study_splits,
    output:
        table=f"{RESULTS}/metrics/{{study}}.parquet",
        markdown=report(f"{RESULTS}/metrics/{{study}}.md", caption="../report/experiments.rst",
                        category="Experiments", subcategory="{study}"),
        plot=report(f"{RESULTS}/figures/{{study}}.png", caption="../report/experiments.rst",
                    category="Experiments", subcategory="{study}"),
    params:
        settings=study_registration,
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
        "--results {input.results} --splits {input.splits} --settings {params.settings:q} "
        "--out {output.table} "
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
    fold_splits,
    study_table,
    noise,
    table3,
    seams,
    prediction,
    cross_subject,
    paper_tables,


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


rule cross_subject:
    input:
        study_target("cross_subject"),
    default_target: False


# Every table of the paper and its supplementary: Table 2, Table 3 (tau), Table 4 (sparse
# keypoints) and each study. A config that names no rows for one says so in one line.
# The run's summary and error floors too: the report of this target opens on them.
rule paper_tables:
    input:
        f"{RESULTS}/metrics/summary.md",
        f"{RESULTS}/metrics/floors.md",
        f"{RESULTS}/metrics/table2/summary.md",
        f"{RESULTS}/metrics/table4/summary.md",
        [f for study in STUDY_NAMES for f in study_target(study)],
    default_target: False


if EXPERIMENTS["in_all"]:  # every study the config gives rows
    FINAL_TARGETS.extend(f for study in STUDY_NAMES if EXPERIMENTS[study]
                         for f in study_target(study))
