# Stage 3: train / validation / test (interpolation, extrapolation) splits (paper, supp. "Dataset") and
# cross-subject folds (supp. "Cross-subject generalization"), from the frames table.


# A checkpoint: the number of registration shards follows the size of the test split.
checkpoint splits:
    # before the long trainings (priority 30 and less): it unlocks a garment's whole chain
    priority: 40
    input:
        frames=f"{RESULTS}/normalized/{{garment}}/frames.parquet",
    output:
        splits=f"{RESULTS}/splits/{{garment}}.parquet",
        cross=f"{RESULTS}/splits/{{garment}}_cross_subject.parquet",
    params:
        settings=settings_json(config["splits"]),
    wildcard_constraints:
        garment=wildcard_choice(GARMENTS),
    log:
        f"{LOGS}/splits/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/splits/{{garment}}.tsv",
    conda:
        "../../envs/core.yaml"
    shell:
        "python -m clothreg splits --frames {input.frames} --out {output.splits} "
        "--cross-out {output.cross} --settings {params.settings:q} "
        "--garment {wildcards.garment} > {log} 2>&1"


rule splits_table:
    input:
        expand(f"{RESULTS}/splits/{{garment}}.parquet", garment=GARMENTS),
    output:
        report(f"{RESULTS}/splits/sets.md", caption="../report/splits.rst", category="Data"),
    params:
        garments=" ".join(GARMENTS),
    log:
        f"{LOGS}/splits/table.log",
    benchmark:
        f"{RESULTS}/benchmarks/splits/table.tsv",
    conda:
        "../../envs/core.yaml"
    shell:
        "python -m clothreg splits-table --splits {input} --garments {params.garments} "
        "--out {output} > {log} 2>&1"


FINAL_TARGETS.extend(
    expand(f"{RESULTS}/splits/{{garment}}{{suffix}}.parquet", garment=GARMENTS,
           suffix=["", "_cross_subject"])
    + [f"{RESULTS}/splits/sets.md"]
)
