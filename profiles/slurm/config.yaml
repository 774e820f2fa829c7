# SLURM cluster execution (snakemake-executor-plugin-slurm), see docs/slurm.md:
#   snakemake --profile profiles/slurm --configfile config/paper.yaml
# Resource figures are for the paper's scale (4 garments, ~13k frames, 100k-iteration
# priors, one GPU per training/registration job). Memory in MB, runtime in minutes;
# `attempt` is 1, 2, 3 over the retries, so a job killed for memory or time asks for
# more. CPUs per job = the rule's `threads` (from the config: prior.threads,
# registration.threads, ...). A rule named here that the workflow does not have is
# never matched, so the list can run ahead of the stages.
# (profiles/default, the workflow's own profile, is read too and wins on the keys it
# sets: `cores: all` and rerun-incomplete/printshellcmds/show-failed-logs.)
executor: slurm
jobs: 200                      # SLURM jobs queued or running at once
retries: 2                     # resubmit a failed job twice (node failure, preemption, OOM)
keep-going: true               # one failed garment or shard does not stop the others
latency-wait: 60               # shared file systems show a finished job's outputs late
max-status-checks-per-second: 1

# Portable defaults: no accounting database is needed. The user's default account is
# used (add `slurm_account=<name>` to default-resources where one is required), and job
# states come from squeue (with accounting, `--slurm-status-command sacct` also finds
# jobs that left the queue long ago).
slurm-no-account: true
slurm-status-command: squeue
slurm-init-seconds-before-status-checks: 5
slurm-requeue: true            # a preempted or node-failed job goes back to the queue

# Rules that only write a table or list a folder are `localrules` of the workflow:
# they run where Snakemake runs, never as cluster jobs.
default-resources:
  mem_mb: "2000 * attempt"
  runtime: "30 * attempt"
  # slurm_partition: "cpu"     # where the cluster has no default partition

set-resources:
  # memory and time per rule
  simulate:       {mem_mb: "8000 * attempt", runtime: "720 * attempt"}
  sim_quality:    {mem_mb: "8000 * attempt", runtime: "30 * attempt"}
  ingest:         {mem_mb: "16000 * attempt", runtime: "60 * attempt"}
  normalize:      {mem_mb: "16000 * attempt", runtime: "60 * attempt"}
  splits:         {mem_mb: "4000 * attempt", runtime: "15 * attempt"}
  scans:          {mem_mb: "16000 * attempt", runtime: "480 * attempt"}
  scan_noise:     {mem_mb: "8000 * attempt", runtime: "60 * attempt"}
  bake_uv:        {mem_mb: "16000 * attempt", runtime: "120 * attempt"}
  prior_quality:  {mem_mb: "8000 * attempt", runtime: "60 * attempt"}
  eval_coarse:    {mem_mb: "8000 * attempt", runtime: "30 * attempt"}
  evaluate:       {mem_mb: "4000 * attempt", runtime: "30 * attempt"}
  figures:        {mem_mb: "8000 * attempt", runtime: "30 * attempt"}
  tune_coarse_eval: {mem_mb: "8000 * attempt", runtime: "30 * attempt"}
  export_model:   {mem_mb: "8000 * attempt", runtime: "30 * attempt"}
  export_scans_ply: {mem_mb: "8000 * attempt", runtime: "30 * attempt"}
  train_synorim:  {mem_mb: "32000 * attempt", runtime: "1440 * attempt"}
  infer_coarse:   {mem_mb: "16000 * attempt", runtime: "240 * attempt"}
  train_baseline: {mem_mb: "32000 * attempt", runtime: "1440 * attempt"}
  run_baseline:   {mem_mb: "16000 * attempt", runtime: "240 * attempt"}
  tune_coarse:    {mem_mb: "16000 * attempt", runtime: "240 * attempt"}
  train_prior:    {mem_mb: "32000 * attempt", runtime: "2880 * attempt"}
  register_shard: {mem_mb: "16000 * attempt", runtime: "240 * attempt"}
  register_scans: {mem_mb: "16000 * attempt", runtime: "240 * attempt"}
  error_floors:   {mem_mb: "16000 * attempt", runtime: "120 * attempt"}
  tune_registration: {mem_mb: "16000 * attempt", runtime: "480 * attempt"}
# GPUs are not listed here: each rule asks for its own (`gpu` resource, `sbatch --gpus=1`)
# from its stage's device in the config: one for `cuda`, one for `auto` where the run
# sees GPUs (CLOTHREG_GPUS=N on a login node that has none), none for `cpu`; and one for
# `scans` with `backend: egl`. tests/test_resources.py checks the rules against this.
# Add gpu_model: "a100" to a rule here to ask for a model, slurm_partition: "gpu" where
# GPUs live in their own partition.

# Job groups: the jobs of one group that depend on each other run in one SLURM job, in
# order (resources: the largest of them); up to `group-components` unconnected
# ones are bundled side by side (resources summed, at most `cores` wide). Only rules
# upstream of the splits checkpoint are grouped: Snakemake 9.27 fails (KeyError in
# dag.update_ready) on grouped jobs that a checkpoint's DAG update creates. GPU rules
# are never grouped: their fan-out is bounded by registration.frames_per_job instead.
groups:
  ingest: prep
  normalize: prep
  sim_quality: prep
group-components:
  prep: 4
