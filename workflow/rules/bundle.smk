# Stage 9: the garment bundle (everything `clothreg register --model` needs, without the
# results tree), and the registration of a user's scans with it (config `user_scans`:
# garment -> folder of PLY scans), in shards of `registration.frames_per_job` scans.
rule export_model:
    input:
        **dataset_files(f"{RESULTS}/normalized/{{garment}}"),
        prior=f"{RESULTS}/models/{{garment}}/prior/model.safetensors",
        synorim=f"{RESULTS}/models/{{garment}}/synorim/model.safetensors",
        layout=f"{RESULTS}/uv/{{garment}}/layout.safetensors",
        maps=f"{RESULTS}/uv/{{garment}}/maps.npy",
        splits=f"{RESULTS}/splits/{{garment}}.parquet",
        scans=f"{RESULTS}/scans/{{garment}}/train.npz",
    output:
        directory(BUNDLE),
    params:
        run=lambda wc, output: os.path.dirname(os.path.dirname(output[0])),
        settings=settings_json(variant_settings("ours")),
        synorim=settings_json(SYNORIM),
        seed=config["seed"],
    wildcard_constraints:
        garment=wildcard_choice(GARMENTS),
    log:
        f"{LOGS}/export_model/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/export_model/{{garment}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg export-model --run {params.run} --garment {wildcards.garment} "
        "--out {output} --settings {params.settings:q} --synorim {params.synorim:q} "
        "--seed {params.seed} > {log} 2>&1"


FINAL_TARGETS.extend(expand(BUNDLE, garment=GARMENTS))


# Test scans as a user's capture would give them: PLY point clouds in world coordinates
# (the smoke run registers such a folder with `user_scans`).
rule export_scans_ply:
    input:
        **dataset_files(f"{RESULTS}/normalized/{{garment}}"),
        scans=f"{RESULTS}/scans/{{garment}}/{{scanset}}.npz",
    output:
        directory(f"{RESULTS}/scan_ply/{{garment}}/{{scanset}}_{{n}}"),
    params:
        normalized=lambda wc: f"{RESULTS}/normalized/{wc.garment}",
    wildcard_constraints:
        garment=wildcard_choice(GARMENTS),
        scanset=r"validation|test(_(gaussian|laplace)_[0-9]+(\.[0-9]+)?)?",
        n=r"\d+",
    log:
        f"{LOGS}/export_scans_ply/{{garment}}_{{scanset}}_{{n}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/export_scans_ply/{{garment}}_{{scanset}}_{{n}}.tsv",
    conda:
        "../../envs/render.yaml"
    shell:
        "python -m clothreg export-scans --scans {input.scans} --normalized {params.normalized} "
        "--count {wildcards.n} --out {output} > {log} 2>&1"


# A checkpoint: the number of shards follows the number of scans in the folder.
checkpoint user_scans_list:
    input:
        lambda wc: USER_SCANS[wc.garment],
    output:
        f"{RESULTS}/user_scans/{{garment}}/scans.txt",
    wildcard_constraints:
        garment=wildcard_choice(sorted(USER_SCANS)),
    log:
        f"{LOGS}/user_scans/{{garment}}_list.log",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg list-scans --scan {input:q} --out {output} > {log} 2>&1"


rule register_scans:
    input:
        bundle=BUNDLE,
        listing=f"{RESULTS}/user_scans/{{garment}}/scans.txt",
        scans=lambda wc: USER_SCANS[wc.garment],
    output:
        directory(f"{RESULTS}/user_scans/{{garment}}/shard_{{shard}}"),
    params:
        frames_per_job=config["registration"]["frames_per_job"],
        fit_rule=settings_json(config["fit_rule"]),
    wildcard_constraints:
        garment=wildcard_choice(sorted(USER_SCANS)),
        shard=r"\d+",
    threads: config["registration"]["threads"]
    resources:
        gpu=gpus_for(config["registration"]["defaults"].get("device", "auto")),
    log:
        f"{LOGS}/register_scans/{{garment}}_{{shard}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/register_scans/{{garment}}_{{shard}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg register --model {input.bundle} --scan {input.scans:q} "
        "--shard {wildcards.shard} --frames-per-job {params.frames_per_job} "
        "--fit-rule {params.fit_rule:q} --threads {threads} --keep-going --no-progress "
        "--out {output} > {log} 2>&1"


rule user_scans_table:
    input:
        user_scan_shards,
    output:
        table=f"{RESULTS}/user_scans/{{garment}}/frames.parquet",
        # the report shows this one: it cannot show a parquet file (binary)
        markdown=report(f"{RESULTS}/user_scans/{{garment}}/frames.md",
                        caption="../report/user_scans.rst", category="Your scans"),
    wildcard_constraints:
        garment=wildcard_choice(sorted(USER_SCANS)),
    log:
        f"{LOGS}/user_scans/{{garment}}_table.log",
    benchmark:
        f"{RESULTS}/benchmarks/user_scans_table/{{garment}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg register-table --shards {input} --out {output.table} "
        "--out-md {output.markdown} > {log} 2>&1"


FINAL_TARGETS.extend(
    expand(f"{RESULTS}/user_scans/{{garment}}/frames.parquet", garment=sorted(USER_SCANS))
)
