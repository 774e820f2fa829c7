# Stage: UV displacement maps (paper Sec. 3.1). The layout (Φ, Ψ, mask, per-channel scale)
# of each garment's mean shape, and its training frames baked into normalised maps.

UV = f"{RESULTS}/uv/{{garment}}"


rule bake_uv:
    # before the long trainings (priority 30 and less): it unlocks a garment's whole chain
    priority: 40
    input:
        unpack(normalized_files),
        splits=f"{RESULTS}/splits/{{garment}}.parquet",
    output:
        layout=f"{UV}/layout.safetensors",
        maps=f"{UV}/maps.npy",
        frames=f"{UV}/frames.npy",
        stats=f"{UV}/stats.json",
        mask=report(
            f"{UV}/mask.png",
            caption="../report/uv_mask.rst",
            category="UV maps",
            subcategory="{garment}",
        ),
    params:
        data=normalized_folder,
        out=lambda wc: f"{RESULTS}/uv/{wc.garment}",
        settings=settings_json(UV_BAKE),
    wildcard_constraints:
        garment=MODEL_GARMENTS,
    threads: config["uv"]["threads"]
    log:
        f"{LOGS}/bake_uv/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/bake_uv/{{garment}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg bake-uv --data {params.data} --splits {input.splits} --out {params.out} "
        "--settings {params.settings:q} --threads {threads} --garment {wildcards.garment} "
        "> {log} 2>&1"


# A rule of its own: a change of uv.previews redraws the picture, not the bake and every
# job after it.
rule preview_uv:
    input:
        layout=f"{UV}/layout.safetensors",
        maps=f"{UV}/maps.npy",
    output:
        report(
            f"{UV}/previews/maps.png",
            caption="../report/uv_maps.rst",
            category="UV maps",
            subcategory="{garment}",
        ),
    params:
        out=lambda wc: f"{RESULTS}/uv/{wc.garment}/previews",
        n=config["uv"]["previews"],
    wildcard_constraints:
        garment=MODEL_GARMENTS,
    log:
        f"{LOGS}/preview_uv/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/preview_uv/{{garment}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg preview-uv --layout {input.layout} --maps {input.maps} "
        "--out {params.out} -n {params.n} --garment {wildcards.garment} > {log} 2>&1"


FINAL_TARGETS.extend(expand(f"{RESULTS}/uv/{{garment}}/{{name}}", garment=GARMENTS,
                            name=["stats.json", "previews/maps.png"]))
