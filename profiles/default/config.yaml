# Local execution (workstation or a single GPU node): `snakemake --cores all`.
cores: all
printshellcmds: true
rerun-incomplete: true
keep-going: false
latency-wait: 5
show-failed-logs: true
