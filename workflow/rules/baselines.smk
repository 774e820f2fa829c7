# Stage 9: the baselines of the paper's Table 2 (and the sparse-keypoint variants of its
# Table 4) on the same scans, splits and metrics as the method: SyNoRiM + Laplacian /
# Laplacian-preconditioned / ARAP refinement, PCA, compositional VAE, 3D-CODED (+ opt.).
import re

BASELINES = config["baselines"]
BASELINE_SETTINGS = json.dumps(BASELINES, sort_keys=True)
BASELINE_MODELS = ("pca", "vae", "3dcoded")
BASELINE_FIXED = ("lap_reg", "lap_precond", "arap", "pca", "vae", "3dcoded", "3dcoded_opt")
BASELINE_KEYPOINTS = re.compile(r"^(pca|vae)_kp[0-9]+$")
# The rows of the paper's Table 2 and Table 4, for the `table2` and `table4` targets.
TABLE2_METHODS = ["synorim", "lap_reg", "lap_precond", "arap", "3dcoded", "3dcoded_opt", "pca",
                  "vae", "ours"]
TABLE4_METHODS = [f"{m}_kp{n}" for m in ("pca", "vae", "ours") for n in (50, 100, 200)]
TABLE_METHODS = {"table2": TABLE2_METHODS, "table4": TABLE4_METHODS}


def baseline_methods():
    """Every baseline name this run can produce (fixed rows + keypoint variants named in
    the config, plus the paper's N_k = 50, 100, 200)."""
    named = [m for m in EVALUATED if BASELINE_KEYPOINTS.match(m)]
    default = [f"{m}_kp{n}" for m in ("pca", "vae") for n in (50, 100, 200)]
    return list(dict.fromkeys([*BASELINE_FIXED, *default, *named]))


def baseline_model(method):
    if method.startswith("3dcoded"):
        return "3dcoded"
    base = method.split("_kp")[0]
    return base if base in ("pca", "vae") else None


for _method in baseline_methods():
    BASELINE_RESULTS[_method] = (
        lambda garment, m=_method: [f"{RESULTS}/baselines/{m}/{garment}/test.npz"]
    )


def baseline_training_inputs(wildcards):
    if wildcards.model == "vae":
        return {"layout": f"{RESULTS}/uv/{wildcards.garment}/layout.safetensors",
                "maps": f"{RESULTS}/uv/{wildcards.garment}/maps.npy"}
    if wildcards.model == "3dcoded":
        return {"scans": f"{RESULTS}/scans/{wildcards.garment}/train.npz"}
    return {}


def baseline_run_inputs(wildcards):
    inputs = {}
    model = baseline_model(wildcards.method)
    if model:
        inputs["model"] = f"{RESULTS}/models/{wildcards.garment}/{model}/model.safetensors"
    if wildcards.method in ("lap_reg", "lap_precond", "arap", "pca", "vae"):
        inputs["coarse"] = f"{RESULTS}/coarse/synorim/{wildcards.garment}/test.npz"
    return inputs


rule train_baseline:
    input:
        unpack(baseline_training_inputs),
        **dataset_files(f"{RESULTS}/normalized/{{garment}}"),
        splits=f"{RESULTS}/splits/{{garment}}.parquet",
    output:
        model=f"{RESULTS}/models/{{garment}}/{{model}}/model.safetensors",
        config=f"{RESULTS}/models/{{garment}}/{{model}}/config.json",
        summary=f"{RESULTS}/models/{{garment}}/{{model}}/summary.json",
    params:
        normalized=lambda wc: f"{RESULTS}/normalized/{wc.garment}",
        out=lambda wc: f"{RESULTS}/models/{wc.garment}/{wc.model}",
        extra=lambda wc, input: (
            f"--uv {RESULTS}/uv/{wc.garment}" if wc.model == "vae"
            else f"--scans {input.scans}" if wc.model == "3dcoded" else ""
        ),
        settings=BASELINE_SETTINGS,
        seed=config["seed"],
    wildcard_constraints:
        model=wildcard_choice(BASELINE_MODELS),
        garment=wildcard_choice(GARMENTS),
    threads: BASELINES["threads"]
    log:
        f"{LOGS}/train_baseline/{{model}}_{{garment}}.log",
    conda:
        "../../envs/torch.yaml"
    shell:
        "{CLOTHREG} train-baseline --method {wildcards.model} --normalized {params.normalized} "
        "--splits {input.splits} {params.extra} --out {params.out} --settings '{params.settings}' "
        "--seed {params.seed} --threads {threads} --garment {wildcards.garment} > {log} 2>&1"


rule run_baseline:
    input:
        unpack(baseline_run_inputs),
        **dataset_files(f"{RESULTS}/normalized/{{garment}}"),
        scans=f"{RESULTS}/scans/{{garment}}/test.npz",
    output:
        f"{RESULTS}/baselines/{{method}}/{{garment}}/test.npz",
    params:
        normalized=lambda wc: f"{RESULTS}/normalized/{wc.garment}",
        model=lambda wc: (
            f"--model {RESULTS}/models/{wc.garment}/{baseline_model(wc.method)}"
            if baseline_model(wc.method) else ""
        ),
        coarse=lambda wc, input: f"--coarse {input.coarse}" if "coarse" in input.keys() else "",
        settings=BASELINE_SETTINGS,
        seed=config["seed"],
    wildcard_constraints:
        method=wildcard_choice(baseline_methods()),
        garment=wildcard_choice(GARMENTS),
    threads: BASELINES["threads"]
    log:
        f"{LOGS}/run_baseline/{{method}}_{{garment}}.log",
    conda:
        "../../envs/torch.yaml"
    shell:
        "{CLOTHREG} run-baseline --method {wildcards.method} --normalized {params.normalized} "
        "--scans {input.scans} {params.coarse} {params.model} --out {output} "
        "--settings '{params.settings}' --seed {params.seed} --threads {threads} "
        "--garment {wildcards.garment} --no-progress > {log} 2>&1"


def table_rule_inputs(methods):
    known = [m for m in methods if m in VARIANTS or m in COARSE_METHODS or m in BASELINE_RESULTS]
    return expand(f"{RESULTS}/metrics/{{method}}/{{garment}}.parquet", method=known,
                  garment=GARMENTS)


def table_methods(methods):
    return [m for m in methods if m in VARIANTS or m in COARSE_METHODS or m in BASELINE_RESULTS]


# `snakemake table2` / `snakemake table4`: the paper's full Table 2 (and the keypoint
# Table 4) whatever `evaluation.methods` lists, in metrics/table{2,4}/ (summary.md etc.).
rule aggregate_table:
    input:
        lambda wc: expand(f"{RESULTS}/metrics/{{method}}/{{garment}}.parquet",
                          method=table_methods(TABLE_METHODS[wc.table]), garment=GARMENTS),
    output:
        frames=f"{RESULTS}/metrics/{{table}}/frames.parquet",
        summary=f"{RESULTS}/metrics/{{table}}/summary.parquet",
        table=f"{RESULTS}/metrics/{{table}}/summary.md",
    params:
        methods=lambda wc: " ".join(table_methods(TABLE_METHODS[wc.table])),
        out=lambda wc: f"{RESULTS}/metrics/{wc.table}",
    wildcard_constraints:
        table="table2|table4",
    log:
        f"{LOGS}/aggregate/{{table}}.log",
    conda:
        "../../envs/core.yaml"
    shell:
        "{CLOTHREG} aggregate --tables {input} --methods {params.methods} "
        "--out-dir {params.out} > {log} 2>&1"


rule table2:
    input:
        f"{RESULTS}/metrics/table2/summary.md",
    default_target: False
    shell:
        "cat {input}"


rule table4:
    input:
        f"{RESULTS}/metrics/table4/summary.md",
    default_target: False
    shell:
        "cat {input}"
