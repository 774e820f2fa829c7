# Stage 1 (embedded default): garments simulated with MuJoCo, one job per garment,
# and their quality report (strain, body penetration, jumps, wrinkles, renders).


rule simulate:
    # before the long trainings (priority 30 and less): it unlocks a garment's whole chain
    priority: 40
    output:
        **dataset_files(f"{RESULTS}/data/{{garment}}"),
    params:
        settings=settings_json(config.get("simulation", {})),
        pattern=lambda wc: garment_config(wc)["pattern"],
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
