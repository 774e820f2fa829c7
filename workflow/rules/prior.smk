# Stage: the diffusion shape prior (paper Sec. 3.2): a DDPM per garment on its UV
# displacement maps, then a prior-quality report of unconditional samples.

# The prior (`prior`) and any prior_variants entry (`prior_x0`, ...) share one rule.
PRIORS = f"{RESULTS}/models/{{garment}}/{{prior}}"
PRIOR = f"{RESULTS}/models/{{garment}}/prior"
PRIOR_DEVICE = config["prior"].get("device", "auto")


rule train_prior:
    input:
        layout=f"{RESULTS}/uv/{{garment}}/layout.safetensors",
        maps=f"{RESULTS}/uv/{{garment}}/maps.npy",
    output:
        model=f"{PRIORS}/model.safetensors",
        config=f"{PRIORS}/config.json",
        layout=f"{PRIORS}/layout.safetensors",
        losses=f"{PRIORS}/losses.parquet",
        loss=report(
            f"{PRIORS}/loss.png",
            caption="../report/prior_loss.rst",
            category="Shape prior",
            subcategory="{garment}",
        ),
        samples=report(
            f"{PRIORS}/samples.png",
            caption="../report/prior_samples.rst",
            category="Shape prior",
            subcategory="{garment}",
        ),
    params:
        out=lambda wc: f"{RESULTS}/models/{wc.garment}/{wc.prior}",
        settings=lambda wc: settings_json(prior_training_block(wc.prior)),
        # MLflow's name of the run: the garment, and the variant's name beside it
        name=lambda wc: wc.garment if wc.prior == "prior" else f"{wc.garment}/{wc.prior}",
        seed=config["seed"],
    wildcard_constraints:
        garment=MODEL_GARMENTS,
        prior=wildcard_choice(PRIOR_NAMES),
    # after SyNoRiM's training, before the baselines' (see train_synorim)
    priority: 20
    threads: config["prior"]["threads"]
    resources:
        gpu=lambda wc: gpus_for(prior_block(wc.prior).get("device", "auto")),
    log:
        f"{LOGS}/train_prior/{{garment}}_{{prior}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/train_prior/{{garment}}_{{prior}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg train-prior --layout {input.layout} --maps {input.maps} "
        "--out {params.out} --settings {params.settings:q} --seed {params.seed} --garment {params.name} "
        "--threads {threads} > {log} 2>&1"


rule prior_quality:
    input:
        model=f"{PRIOR}/model.safetensors",
        config=f"{PRIOR}/config.json",
        maps=f"{RESULTS}/uv/{{garment}}/maps.npy",
        template=f"{RESULTS}/data/{{garment}}/template.obj",
    output:
        table=f"{PRIOR}/quality/quality.parquet",
        summary=f"{PRIOR}/quality/quality.json",
        grid=report(
            f"{PRIOR}/quality/quality.png",
            caption="../report/prior_quality.rst",
            category="Shape prior",
            subcategory="{garment}",
        ),
    params:
        prior=lambda wc: f"{RESULTS}/models/{wc.garment}/prior",
        out=lambda wc: f"{RESULTS}/models/{wc.garment}/prior/quality",
        n=config["prior"]["quality_samples"],
        seed=config["seed"],
        device=PRIOR_DEVICE,
    threads: config["prior"]["threads"]
    resources:
        gpu=gpus_for(PRIOR_DEVICE),
    log:
        f"{LOGS}/prior_quality/{{garment}}.log",
    benchmark:
        f"{RESULTS}/benchmarks/prior_quality/{{garment}}.tsv",
    conda:
        "../../envs/torch.yaml"
    shell:
        "python -m clothreg prior-quality --prior {params.prior} --maps {input.maps} "
        "--template {input.template} --out {params.out} -n {params.n} --seed {params.seed} "
        "--garment {wildcards.garment} --device {params.device} --threads {threads} > {log} 2>&1"


FINAL_TARGETS.extend(
    expand(f"{RESULTS}/models/{{garment}}/prior/quality/quality.json", garment=GARMENTS)
)
