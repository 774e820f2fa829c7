# The `tune` target: settings swept on the validation frames only (held out of every
# training, disjoint from the test sets). Its curves are what the config's settings are
# read from; no rule here reads a test scan or a test metric.
TUNE = f"{RESULTS}/tune"
TUNE_ITERATIONS = config["tune"]["coarse_iterations"]


rule tune_coarse:
    input:
        model=f"{RESULTS}/models/{{garment}}/synorim/model.safetensors",
        scans=f"{RESULTS}/scans/{{garment}}/validation.npz",
        **dataset_files(f"{RESULTS}/normalized/{{garment}}"),
    output:
        f"{TUNE}/coarse/{{garment}}/iterations_{{iterations}}.npz",
    params:
        normalized=lambda wc: f"{RESULTS}/normalized/{wc.garment}",
        model=lambda wc: f"{RESULTS}/models/{wc.garment}/synorim",
        settings=lambda wc: settings_json({**SYNORIM, "test_iterations": int(wc.iterations)}),
        seed=config["seed"],
    wildcard_constraints:
        garment=wildcard_choice(GARMENTS),
        iterations=r"\d+",
    threads: SYNORIM["threads"]
    resources:
        gpu=coarse_gpus("synorim"),
    log:
        f"{LOGS}/tune/coarse_{{garment}}_{{iterations}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/tune/coarse_{{garment}}_{{iterations}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg infer-coarse --method synorim --normalized {params.normalized} "
        "--scans {input.scans} --model {params.model} --out {output} --seed {params.seed} "
        "--threads {threads} --settings {params.settings:q} "
        "--garment {wildcards.garment} --no-progress > {log} 2>&1"


rule tune_coarse_eval:
    input:
        results=expand(f"{TUNE}/coarse/{{{{garment}}}}/iterations_{{k}}.npz", k=TUNE_ITERATIONS),
        splits=f"{RESULTS}/splits/{{garment}}.parquet",
        **dataset_files(f"{RESULTS}/normalized/{{garment}}"),
    output:
        f"{TUNE}/coarse/{{garment}}.csv",
    params:
        normalized=lambda wc: f"{RESULTS}/normalized/{wc.garment}",
        results=lambda wc, input: " ".join(
            f"iterations_{k}={p}" for k, p in zip(TUNE_ITERATIONS, input.results)
        ),
    wildcard_constraints:
        garment=wildcard_choice(GARMENTS),
    log:
        f"{LOGS}/tune/coarse_eval_{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/tune/coarse_eval_{{garment}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg eval-coarse --normalized {params.normalized} --splits {input.splits} "
        "{params.results} --out {output} > {log} 2>&1"


rule tune_registration:
    input:
        prior=f"{RESULTS}/models/{{garment}}/prior/model.safetensors",
        scans=f"{RESULTS}/scans/{{garment}}/validation.npz",
        coarse=f"{RESULTS}/coarse/synorim/{{garment}}/validation.npz",
        splits=f"{RESULTS}/splits/{{garment}}.parquet",
        **dataset_files(f"{RESULTS}/normalized/{{garment}}"),
    output:
        f"{TUNE}/registration/{{garment}}.parquet",
    params:
        prior=lambda wc: f"{RESULTS}/models/{wc.garment}/prior",
        normalized=lambda wc: f"{RESULTS}/normalized/{wc.garment}",
        settings=settings_json(variant_settings(FLOOR_METHOD)),
        sweep=settings_json(config["tune"]["registration"]),
        per_split=config["tune"]["frames_per_split"],
        seed=config["seed"],
    wildcard_constraints:
        garment=wildcard_choice(GARMENTS),
    threads: config["registration"]["threads"]
    resources:
        gpu=gpus_for(variant_settings(FLOOR_METHOD).get("device", "auto")),
    log:
        f"{LOGS}/tune/registration_{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/tune/registration_{{garment}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg tune-registration --prior {params.prior} --scans {input.scans} "
        "--coarse {input.coarse} --splits {input.splits} --normalized {params.normalized} "
        "--settings {params.settings:q} --sweep {params.sweep:q} --per-split {params.per_split} "
        "--seed {params.seed} --threads {threads} --garment {wildcards.garment} "
        "--out {output} > {log} 2>&1"


rule tune_summary:
    input:
        registration=expand(f"{TUNE}/registration/{{garment}}.parquet", garment=GARMENTS),
        coarse=expand(f"{TUNE}/coarse/{{garment}}.csv", garment=GARMENTS),
    output:
        table=f"{TUNE}/summary.md",
        curves=f"{TUNE}/curves.png",
    params:
        garments=" ".join(GARMENTS),
    log:
        f"{LOGS}/tune/summary.log",
    benchmark:
        f"{RESULTS}/benchmarks/tune/summary.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg tune-summary --registration {input.registration} "
        "--coarse {input.coarse} --garments {params.garments} --out-md {output.table} "
        "--out-png {output.curves} > {log} 2>&1"


rule tune:
    input:
        f"{TUNE}/summary.md",
        f"{TUNE}/curves.png",


if config["tune"]["in_all"]:
    FINAL_TARGETS.extend([f"{TUNE}/summary.md", f"{TUNE}/curves.png"])
