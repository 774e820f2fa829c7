# Stage 4: synthetic partial scans. Seven depth images per frame (pyrender, headless),
# fused into P points with normals (open3d), for every test frame and an evenly spread
# subset of training frames; then the noisy variants of the robustness experiment.
SCANS = f"{RESULTS}/scans/{{garment}}"


rule scans:
    # before the long trainings (priority 30 and less): it unlocks a garment's whole chain
    priority: 40
    input:
        unpack(normalized_files),
        splits=f"{RESULTS}/splits/{{garment}}.parquet",
    output:
        test=f"{SCANS}/test.npz",
        validation=f"{SCANS}/validation.npz",
        train=f"{SCANS}/train.npz",
        quality=f"{SCANS}/quality.parquet",
        preview=report(
            f"{SCANS}/preview.png",
            caption="../report/scans.rst",
            category="Scans",
            subcategory="{garment}",
        ),
    params:
        data=normalized_folder,
        out=lambda wc: f"{RESULTS}/scans/{wc.garment}",
        settings=settings_json(SCAN_RENDER),
        seed=config["seed"],
    wildcard_constraints:
        garment=MODEL_GARMENTS,
    resources:
        # pyrender's EGL backend renders on the GPU (osmesa on the CPU)
        gpu=1 if config["scans"]["backend"] == "egl" else 0,
    log:
        f"{LOGS}/scans/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/scans/{{garment}}.tsv",
    conda:
        "../../envs/render.yaml"
    shell:
        "python -m clothreg scans --data {params.data} --splits {input.splits} --out-dir {params.out} "
        "--settings {params.settings:q} --seed {params.seed} --preview "
        "--garment {wildcards.garment} > {log} 2>&1"


rule scan_noise:
    input:
        f"{SCANS}/test.npz",
    output:
        f"{SCANS}/test_{{kind}}_{{level}}.npz",
    params:
        settings=settings_json(SCAN_NOISE),
        seed=config["seed"],
    wildcard_constraints:
        garment=wildcard_choice(GARMENTS),
        kind="gaussian|laplace",
        level=r"[0-9]+(\.[0-9]+)?",
    log:
        f"{LOGS}/scan_noise/{{garment}}_{{kind}}_{{level}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/scan_noise/{{garment}}_{{kind}}_{{level}}.tsv",
    conda:
        "../../envs/render.yaml"
    shell:
        "python -m clothreg noise --scans {input} --out {output} --kind {wildcards.kind} "
        "--level {wildcards.level} --settings {params.settings:q} "
        "--seed {params.seed} --garment {wildcards.garment} > {log} 2>&1"


FINAL_TARGETS.extend(
    expand(f"{SCANS}/{{name}}.npz", garment=GARMENTS, name=["test", "train"])
    + expand(f"{SCANS}/test_{{variant}}.npz", garment=GARMENTS, variant=SCAN_NOISE_VARIANTS)
)
