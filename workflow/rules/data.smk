# Stage 1: datasets. Ingestion of a user's registered frames into the dataset format.
# (The embedded simulated default joins here as its own rule.)


rule ingest:
    # before the long trainings (priority 30 and less): it unlocks a garment's whole chain
    priority: 40
    input:
        frames=lambda wc: garment_config(wc)["frames"],
        template=lambda wc: garment_config(wc)["template"],
    output:
        **dataset_files(f"{RESULTS}/data/{{garment}}"),
    params:
        table=lambda wc: (
            f"--table {garment_config(wc)['table']}" if garment_config(wc)["table"] else ""
        ),
        units=lambda wc: garment_config(wc)["units"],
        files=lambda wc: (
            f"--pattern {shlex.quote(garment_config(wc)['files'])}"
            if garment_config(wc).get("files") else ""
        ),
        out=lambda wc: f"{RESULTS}/data/{wc.garment}",
    wildcard_constraints:
        garment=wildcard_choice(garments_with_source("ingest")),
    log:
        f"{LOGS}/ingest/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/ingest/{{garment}}.tsv",
    conda:
        "../../envs/core.yaml"
    shell:
        "python -m clothreg ingest --frames {input.frames} --template {input.template} {params.table} "
        "{params.files} --units {params.units} --garment {wildcards.garment} --out {params.out} > {log} 2>&1"
