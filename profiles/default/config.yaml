# Local execution (workstation or a single GPU node): `snakemake --cores all`.
# Snakemake reads this workflow profile after any --profile and lets it win, so it sets
# only what suits every executor (keep-going, latency-wait: see profiles/slurm).
cores: all
printshellcmds: true
rerun-incomplete: true
show-failed-logs: true
# Inputs up to this size are compared by checksum when their modification time changes
# (Snakemake's default is 1 MB): a template or capture copied again, unchanged, does not
# rerun its chain; an edited one does.
max-checksum-file-size: 16MB
