# Stage 1 (embedded default): garments simulated with MuJoCo, one job per garment,
# and their quality report (strain, body penetration, jumps, wrinkles, renders).
# A garment with a `template` is that mesh simulated as given (its `pattern`, default
# tshirt1, names the cloth), the mannequin fitted into it.
from clothreg.sim.settings import DEFAULT_PATTERN as TEMPLATE_CLOTH


# A missing template stops the run at its start, in one line naming the file.
for _garment in garments_with_source("simulate"):
    require_file(_garment, "template")


rule simulate:
    # before the long trainings (priority 30 and less): it unlocks a garment's whole chain
    priority: 40
    input:
        unpack(lambda wc: {k: v for k, v in garment_config(wc).items() if k == "template"}),
    output:
        **dataset_files(f"{RESULTS}/data/{{garment}}"),
    params:
        settings=lambda wc: simulation_settings(wc.garment),
        pattern=lambda wc: garment_config(wc).get("pattern", TEMPLATE_CLOTH),
        template=lambda wc: (
            f"--template {shlex.quote(garment_config(wc)['template'])}"
            if garment_config(wc).get("template")
            else ""
        ),
        seed=config["seed"],
        out=lambda wc: f"{RESULTS}/data/{wc.garment}",
    wildcard_constraints:
        garment=wildcard_choice(garments_with_source("simulate")),
    threads: 1
    log:
        f"{LOGS}/simulate/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/simulate/{{garment}}.tsv",
    conda:
        "../../envs/sim.yaml"
    shell:
        "python -m clothreg simulate --garment {wildcards.garment} --pattern {params.pattern} "
        "{params.template} "
        "--settings {params.settings:q} --seed {params.seed} --out {params.out} > {log} 2>&1"


rule sim_quality:
    input:
        **dataset_files(f"{RESULTS}/data/{{garment}}"),
    output:
        table=f"{RESULTS}/quality/{{garment}}/quality.parquet",
        frames=f"{RESULTS}/quality/{{garment}}/frames.parquet",
        summary=f"{RESULTS}/quality/{{garment}}/summary.json",
        front=report(
            f"{RESULTS}/quality/{{garment}}/render_front.png",
            caption="../report/simulate_quality.rst",
            category="Simulated data",
            subcategory="{garment}",
            labels={"garment": "{garment}", "view": "front"},
        ),
        side=report(
            f"{RESULTS}/quality/{{garment}}/render_side.png",
            caption="../report/simulate_quality.rst",
            category="Simulated data",
            subcategory="{garment}",
            labels={"garment": "{garment}", "view": "side"},
        ),
    params:
        data=lambda wc: f"{RESULTS}/data/{wc.garment}",
        out=lambda wc: f"{RESULTS}/quality/{wc.garment}",
    wildcard_constraints:
        garment=wildcard_choice(garments_with_source("simulate")),
    log:
        f"{LOGS}/sim_quality/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/sim_quality/{{garment}}.tsv",
    conda:
        "../../envs/sim.yaml"
    shell:
        "python -m clothreg sim-quality --data {params.data} --out {params.out} "
        "--garment {wildcards.garment} > {log} 2>&1"


FINAL_TARGETS.extend(
    expand(
        f"{RESULTS}/quality/{{garment}}/quality.parquet",
        garment=garments_with_source("simulate"),
    )
)
