# Stage 1: datasets. Ingestion of a user's registered frames into the dataset format.
# (The embedded simulated default joins here as its own rule.)

# The rule takes the frame files one by one, not their folder: Snakemake then compares
# their checksums (and the template's; profiles/default raises max-checksum-file-size
# for it), so a capture folder copied again with new modification times does not rerun
# the garment's whole chain, while an edited or added frame does.
INGEST_FRAMES = {garment: listed_frames(garment) for garment in garments_with_source("ingest")}


rule ingest:
    # before the long trainings (priority 30 and less): it unlocks a garment's whole chain
    priority: 40
    input:
        frames=lambda wc: INGEST_FRAMES[wc.garment],
        template=lambda wc: garment_config(wc)["template"],
        table=lambda wc: garment_config(wc)["table"] or [],
    output:
        **dataset_files(f"{RESULTS}/data/{{garment}}"),
    params:
        frames=lambda wc: shlex.quote(garment_config(wc)["frames"]),
        table=lambda wc, input: f"--table {shlex.quote(input.table)}" if input.table else "",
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
        "python -m clothreg ingest --frames {params.frames} --template {input.template:q} {params.table} "
        "{params.files} --units {params.units} --garment {wildcards.garment} --out {params.out} > {log} 2>&1"
