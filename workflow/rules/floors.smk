# Stage 9: error floors. Per garment and test split, the error left when every source of
# error but one is removed (UV round trip, the prior guided by every ground-truth
# vertex, the coarse targets, the nearest training frame), shown beside the method rows.
FLOOR_METHOD = config["evaluation"]["floor_method"]


rule error_floors:
    input:
        prior=f"{RESULTS}/models/{{garment}}/prior/model.safetensors",
        quality=f"{RESULTS}/models/{{garment}}/prior/quality/quality.parquet",
        maps=f"{RESULTS}/uv/{{garment}}/maps.npy",
        coarse=f"{RESULTS}/coarse/synorim/{{garment}}/test.npz",
        splits=f"{RESULTS}/splits/{{garment}}.parquet",
        **dataset_files(f"{RESULTS}/normalized/{{garment}}"),
    output:
        f"{RESULTS}/floors/{{garment}}.parquet",
    params:
        prior=lambda wc: f"{RESULTS}/models/{wc.garment}/prior",
        normalized=lambda wc: f"{RESULTS}/normalized/{wc.garment}",
        settings=settings_json(variant_settings(FLOOR_METHOD)),
        per_split=config["evaluation"]["floor_frames"],
        seed=config["seed"],
    wildcard_constraints:
        garment=wildcard_choice(GARMENTS),
    threads: config["registration"]["threads"]
    resources:
        gpu=gpus_for(variant_settings(FLOOR_METHOD).get("device", "auto")),
    log:
        f"{LOGS}/floors/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/floors/{{garment}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg floors --prior {params.prior} --splits {input.splits} "
        "--normalized {params.normalized} --coarse {input.coarse} --maps {input.maps} "
        "--quality {input.quality} --settings {params.settings:q} --per-split {params.per_split} "
        "--seed {params.seed} --threads {threads} --garment {wildcards.garment} "
        "--out {output} > {log} 2>&1"


rule floors_table:
    input:
        floors=expand(f"{RESULTS}/floors/{{garment}}.parquet", garment=GARMENTS),
        summary=f"{RESULTS}/metrics/summary.parquet",
    output:
        table=report(f"{RESULTS}/metrics/floors.md", caption="../report/floors.rst",
                     category="Results"),
        plot=report(f"{RESULTS}/figures/floors.png", caption="../report/floors.rst",
                    category="Results"),
    params:
        method=FLOOR_METHOD,
    log:
        f"{LOGS}/floors/table.log",
    benchmark:
        f"{RESULTS}/benchmarks/floors/table.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg floors-table --floors {input.floors} --summary {input.summary} "
        "--method {params.method} --out-md {output.table} --out-png {output.plot} > {log} 2>&1"


FINAL_TARGETS.extend([f"{RESULTS}/metrics/floors.md", f"{RESULTS}/figures/floors.png"])
