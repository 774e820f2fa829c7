# Stage 9: the baselines of the paper's Table 2 (and the sparse-keypoint variants of its
# Table 4) on the same scans, splits and metrics as the method: SyNoRiM + Laplacian /
# Laplacian-preconditioned / ARAP refinement, PCA, compositional VAE, 3D-CODED (+ opt.).
rule train_baseline:
    input:
        unpack(normalized_files),
        unpack(baseline_training_inputs),
        splits=f"{RESULTS}/splits/{{garment}}.parquet",
    output:
        model=f"{RESULTS}/models/{{garment}}/{{model}}/model.safetensors",
        config=f"{RESULTS}/models/{{garment}}/{{model}}/config.json",
        summary=f"{RESULTS}/models/{{garment}}/{{model}}/summary.json",
    params:
        normalized=normalized_folder,
        out=lambda wc: f"{RESULTS}/models/{wc.garment}/{wc.model}",
        extra=lambda wc, input: (
            f"--uv {RESULTS}/uv/{wc.garment}" if wc.model == "vae"
            else f"--scans {input.scans}" if wc.model == "3dcoded" else ""
        ),
        settings=lambda wc: baseline_settings(wc.model),
        seed=config["seed"],
    wildcard_constraints:
        model=wildcard_choice(BASELINE_MODELS),
        garment=MODEL_GARMENTS,
    threads: BASELINES["threads"]
    resources:
        gpu=lambda wc: baseline_gpus(wc.model),
    log:
        f"{LOGS}/train_baseline/{{model}}_{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/train_baseline/{{model}}_{{garment}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg train-baseline --method {wildcards.model} --normalized {params.normalized} "
        "--splits {input.splits} {params.extra} --out {params.out} --settings {params.settings:q} "
        "--seed {params.seed} --threads {threads} --garment {wildcards.garment} > {log} 2>&1"


rule run_baseline:
    input:
        unpack(normalized_files),
        unpack(baseline_run_inputs),
        scans=f"{RESULTS}/scans/{{garment}}/{{scanset}}.npz",
    output:
        f"{RESULTS}/baselines/{{method}}/{{garment}}/{{scanset}}.npz",
    params:
        normalized=normalized_folder,
        model=lambda wc: (
            f"--model {RESULTS}/models/{wc.garment}/{model_of(wc.method)}"
            if model_of(wc.method) else ""
        ),
        coarse=lambda wc, input: f"--coarse {input.coarse}" if "coarse" in input.keys() else "",
        settings=lambda wc: baseline_settings(method_of(wc.method).base),
        seed=config["seed"],
    wildcard_constraints:
        method=name_pattern("baseline"),
        garment=MODEL_GARMENTS,
        scanset=TEST_SCAN_SETS,
    threads: BASELINES["threads"]
    resources:
        gpu=lambda wc: baseline_gpus(model_of(wc.method)),
    log:
        f"{LOGS}/run_baseline/{{method}}_{{garment}}_{{scanset}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/run_baseline/{{method}}_{{garment}}_{{scanset}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg run-baseline --method {wildcards.method} "
        "--normalized {params.normalized} "
        "--scans {input.scans} {params.coarse} {params.model} --out {output} "
        "--settings {params.settings:q} --seed {params.seed} --threads {threads} "
        "--garment {wildcards.garment} --no-progress > {log} 2>&1"


# `snakemake table2` / `snakemake table4`: the paper's full Table 2 (and the keypoint
# Table 4) whatever `evaluation.methods` lists, in metrics/table{2,4}/ (summary.md etc.).
rule aggregate_table:
    input:
        lambda wc: expand(f"{RESULTS}/metrics/{{method}}/{{garment}}.parquet",
                          method=table_methods(wc.table), garment=table_garments(wc.table)),
    output:
        frames=f"{RESULTS}/metrics/{{table}}/frames.parquet",
        summary=f"{RESULTS}/metrics/{{table}}/summary.parquet",
        table=report(f"{RESULTS}/metrics/{{table}}/summary.md",
                     caption="../report/paper_table.rst", category="Experiments",
                     subcategory="{table}"),
    params:
        methods=lambda wc: " ".join(table_methods(wc.table)),
        out=lambda wc: f"{RESULTS}/metrics/{wc.table}",
    wildcard_constraints:
        table="table2|table4",
    log:
        f"{LOGS}/aggregate/{{table}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/aggregate/{{table}}.tsv",
    conda:
        "../../envs/core.yaml"
    shell:
        "python -m clothreg aggregate --tables {input} --methods {params.methods} "
        "--out-dir {params.out} > {log} 2>&1"


# Named targets: `snakemake table2` / `snakemake table4` build the paper's full tables
# whatever `evaluation.methods` lists.
localrules:
    table2,
    table4,


rule table2:
    input:
        f"{RESULTS}/metrics/table2/summary.md",
    default_target: False


rule table4:
    input:
        f"{RESULTS}/metrics/table4/summary.md",
    default_target: False
