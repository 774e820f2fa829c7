# Local execution (workstation or a single GPU node): `snakemake --cores all`.
# Snakemake reads this workflow profile after any --profile and lets it win, so it sets
# only what suits every executor (keep-going, latency-wait: see profiles/slurm).
cores: all
printshellcmds: true
rerun-incomplete: true
show-failed-logs: true
