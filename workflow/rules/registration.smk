# Stage 8: registration of every test frame by multi-stage manifold guidance of the
# prior (paper Sec. 3.3), in shards of `registration.frames_per_job` frames; then the
# paper's metrics for every method and their aggregation into Table 2.
rule register_shard:
    input:
        unpack(normalized_files),
        unpack(variant_inputs),
        prior=lambda wc: f"{prior_folder(wc.method, wc.garment)}/model.safetensors",
        scans=method_scans,
        splits=f"{RESULTS}/splits/{{garment}}.parquet",
    output:
        shard=f"{REG}/shard_{{shard}}.npz",
        meshes=directory(f"{REG}/meshes/shard_{{shard}}"),
    params:
        prior=lambda wc: prior_folder(wc.method, wc.garment),
        normalized=normalized_folder,
        coarse=lambda wc, input: f"--coarse {input.coarse}" if "coarse" in input.keys() else "",
        settings=lambda wc: settings_json(variant_settings(wc.method)),
        frames_per_job=config["registration"]["frames_per_job"],
        seed=config["seed"],
    wildcard_constraints:
        method=f"({wildcard_choice(list(VARIANTS))}){ON_NOISY_SCANS}",
        garment=MODEL_GARMENTS,
        shard=r"\d+",
    # see infer_coarse
    priority: 10
    threads: config["registration"]["threads"]
    resources:
        gpu=lambda wc: gpus_for(variant_settings(wc.method).get("device", "auto")),
    log:
        f"{LOGS}/register/{{method}}_{{garment}}_{{shard}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/register/{{method}}_{{garment}}_{{shard}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg register-shard --prior {params.prior} --scans {input.scans} "
        "--splits {input.splits} --normalized {params.normalized} {params.coarse} "
        "--shard {wildcards.shard} --frames-per-job {params.frames_per_job} "
        "--settings {params.settings:q} --seed {params.seed} --threads {threads} "
        "--method {wildcards.method} --garment {wildcards.garment} "
        "--out {output.shard} --meshes {output.meshes} > {log} 2>&1"


rule evaluate:
    input:
        unpack(normalized_files),
        results=method_results,
        splits=f"{RESULTS}/splits/{{garment}}.parquet",
        # every row's fit is checked against the same clean scans, noisy rows' too
        scans=lambda wc: scan_set(wc.garment),
    output:
        f"{RESULTS}/metrics/{{method}}/{{garment}}.parquet",
    params:
        normalized=normalized_folder,
    wildcard_constraints:
        garment=MODEL_GARMENTS,
    log:
        f"{LOGS}/evaluate/{{method}}_{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/evaluate/{{method}}_{{garment}}.tsv",
    conda:
        "../../envs/core.yaml"
    shell:
        "python -m clothreg evaluate --method {wildcards.method} --garment {wildcards.garment} "
        "--results {input.results} --normalized {params.normalized} --splits {input.splits} "
        "--scans {input.scans} --out {output} > {log} 2>&1"


rule aggregate:
    input:
        expand(f"{RESULTS}/metrics/{{method}}/{{garment}}.parquet", method=EVALUATED,
               garment=GARMENTS),
    output:
        frames=f"{RESULTS}/metrics/frames.parquet",
        summary=f"{RESULTS}/metrics/summary.parquet",
        table=report(f"{RESULTS}/metrics/summary.md", caption="../report/summary.rst",
                     category="Results"),
    params:
        methods=" ".join(EVALUATED),
        out=lambda wc, output: os.path.dirname(output.frames),
    log:
        f"{LOGS}/aggregate/aggregate.log",
    benchmark:
        f"{RESULTS}/benchmarks/aggregate/aggregate.tsv",
    conda:
        "../../envs/core.yaml"
    shell:
        "python -m clothreg aggregate --tables {input} --methods {params.methods} "
        "--out-dir {params.out} > {log} 2>&1"


FINAL_TARGETS.extend(
    [f"{RESULTS}/metrics/frames.parquet", f"{RESULTS}/metrics/summary.md"]
)


rule figures:
    input:
        results=lambda wc: [f for m in EVALUATED for f in results_of(m, wc.garment)],
        table=f"{RESULTS}/metrics/frames.parquet",
        scans=f"{RESULTS}/scans/{{garment}}/test.npz",
        **dataset_files(f"{RESULTS}/normalized/{{garment}}"),
    output:
        renders=report(f"{RESULTS}/figures/{{garment}}_renders.png",
                       caption="../report/renders.rst", category="Results",
                       subcategory="{garment}"),
    params:
        normalized=lambda wc: f"{RESULTS}/normalized/{wc.garment}",
        per_split=config["evaluation"]["figure_frames"],
    wildcard_constraints:
        garment=wildcard_choice(GARMENTS),
    log:
        f"{LOGS}/figures/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/figures/{{garment}}.tsv",
    conda:
        "../../envs/core.yaml"
    shell:
        "python -m clothreg figures --frames-table {input.table} --garment {wildcards.garment} "
        "--normalized {params.normalized} --scans {input.scans} --results {input.results} "
        "--per-split {params.per_split} --renders {output.renders} > {log} 2>&1"


rule error_plot:
    input:
        f"{RESULTS}/metrics/frames.parquet",
    output:
        report(f"{RESULTS}/figures/error_plot.png", caption="../report/error_plot.rst",
               category="Results"),
    log:
        f"{LOGS}/figures/error_plot.log",
    benchmark:
        f"{RESULTS}/benchmarks/figures/error_plot.tsv",
    conda:
        "../../envs/core.yaml"
    shell:
        "python -m clothreg figures --frames-table {input} --error-plot {output} > {log} 2>&1"


FINAL_TARGETS.extend(
    [f"{RESULTS}/figures/error_plot.png"]
    + expand(f"{RESULTS}/figures/{{garment}}_renders.png", garment=GARMENTS)
)
