# Stage 6: coarse registration. SyNoRiM (learned bases + robust functional maps) trained
# between the mean template and the training scans; inference of per-vertex targets for
# every scan set, by SyNoRiM and by the simple baselines (mean shape, rigid ICP + snap).
rule train_synorim:
    input:
        unpack(normalized_files),
        splits=f"{RESULTS}/splits/{{garment}}.parquet",
        scans=f"{RESULTS}/scans/{{garment}}/train.npz",
    output:
        model=f"{RESULTS}/models/{{garment}}/synorim/model.safetensors",
        config=f"{RESULTS}/models/{{garment}}/synorim/config.json",
    params:
        normalized=normalized_folder,
        out=lambda wc: f"{RESULTS}/models/{wc.garment}/synorim",
        settings=settings_json(SYNORIM_TRAINING),
        seed=config["seed"],
    wildcard_constraints:
        garment=MODEL_GARMENTS,
    # the longest jobs start first: on 2 cores a late one sets the run's wall time
    priority: 30
    threads: SYNORIM["threads"]
    resources:
        gpu=coarse_gpus("synorim"),
    log:
        f"{LOGS}/train_synorim/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/train_synorim/{{garment}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg train-synorim --normalized {params.normalized} --splits {input.splits} "
        "--scans {input.scans} --out {params.out} --seed {params.seed} --threads {threads} "
        "--settings {params.settings:q} --garment {wildcards.garment} > {log} 2>&1"


rule infer_coarse:
    input:
        unpack(normalized_files),
        unpack(coarse_model),
        scans=f"{RESULTS}/scans/{{garment}}/{{scanset}}.npz",
    output:
        f"{RESULTS}/coarse/{{method}}/{{garment}}/{{scanset}}.npz",
    params:
        normalized=normalized_folder,
        model=lambda wc: (
            f"--model {RESULTS}/models/{wc.garment}/{model_of(wc.method)}"
            if model_of(wc.method) else ""
        ),
        settings=lambda wc: settings_json(coarse_settings(wc.method)),
        seed=config["seed"],
    wildcard_constraints:
        method=wildcard_choice(COARSE_METHODS),
        garment=MODEL_GARMENTS,
        scanset=f"validation|{TEST_SCAN_SETS}",
    # on the critical path: SyNoRiM -> its targets -> register_shard
    priority: 10
    threads: SYNORIM["threads"]
    resources:
        gpu=lambda wc: coarse_gpus(wc.method),
    log:
        f"{LOGS}/infer_coarse/{{method}}_{{garment}}_{{scanset}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/infer_coarse/{{method}}_{{garment}}_{{scanset}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg infer-coarse --method {wildcards.method} --normalized {params.normalized} "
        "--scans {input.scans} {params.model} --out {output} --seed {params.seed} "
        "--threads {threads} --settings {params.settings:q} --garment {wildcards.garment} --no-progress "
        "> {log} 2>&1"


rule eval_coarse:
    input:
        **dataset_files(f"{RESULTS}/normalized/{{garment}}"),
        splits=f"{RESULTS}/splits/{{garment}}.parquet",
        results=expand(f"{RESULTS}/coarse/{{method}}/{{{{garment}}}}/test.npz",
                       method=COARSE_METHODS),
    output:
        f"{RESULTS}/coarse/{{garment}}_eval.csv",
    params:
        normalized=lambda wc: f"{RESULTS}/normalized/{wc.garment}",
        results=lambda wc, input: " ".join(
            f"{m}={p}" for m, p in zip(COARSE_METHODS, input.results)
        ),
    wildcard_constraints:
        garment=wildcard_choice(GARMENTS),
    log:
        f"{LOGS}/eval_coarse/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/eval_coarse/{{garment}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg eval-coarse --normalized {params.normalized} --splits {input.splits} "
        "{params.results} --out {output} > {log} 2>&1"


# Every coarse method on the test scans. SyNoRiM's targets of the validation scans are
# built by the tune target, which reads them.
FINAL_TARGETS.extend(
    expand(f"{RESULTS}/coarse/{{method}}/{{garment}}/test.npz", method=COARSE_METHODS,
           garment=GARMENTS)
    + expand(f"{RESULTS}/coarse/{{garment}}_eval.csv", garment=GARMENTS)
)
