# Stage 2: Procrustes normalisation of every frame to the mean shape; a garment's
# train_frames (registered real frames, an ingest garment) join the analysis, and its
# test_frames (real captures, an ingest garment) are aligned to that mean and appended.


rule normalize:
    # before the long trainings (priority 30 and less): it unlocks a garment's whole chain
    priority: 40
    input:
        unpack(normalize_inputs),
    output:
        **dataset_files(f"{RESULTS}/normalized/{{garment}}"),
        rotations=f"{RESULTS}/normalized/{{garment}}/rotations.npy",
        translations=f"{RESULTS}/normalized/{{garment}}/translations.npy",
    params:
        data=lambda wc: f"{RESULTS}/data/{wc.garment}",
        out=lambda wc: f"{RESULTS}/normalized/{wc.garment}",
        settings=settings_json(config["normalize"]),
        linked=linked_frames_option,
    log:
        f"{LOGS}/normalize/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/normalize/{{garment}}.tsv",
    conda:
        "../../envs/core.yaml"
    shell:
        "python -m clothreg normalize --data {params.data} --out {params.out} "
        "--settings {params.settings:q} {params.linked} --garment {wildcards.garment} "
        "> {log} 2>&1"


FINAL_TARGETS.extend(
    expand(f"{RESULTS}/normalized/{{garment}}/meta.json", garment=GARMENTS)
)
