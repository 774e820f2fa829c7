"""GPU requests: the rules ask a GPU for exactly the jobs that run on one, and the SLURM
profile leaves that to them (issue: two trainings on one GPU, GPUs asked for CPU rules).

Dry runs only (seconds each): a job's resources are printed by ``snakemake -n``.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
PROFILE = REPO / "profiles" / "slurm" / "config.yaml"
SNAKEMAKE = Path(sys.executable).with_name("snakemake")
# Rules whose job runs torch or EGL on the device its stage names (prior, registration,
# SyNoRiM, the refinements, VAE and 3D-CODED, scans with backend egl). Rules after the
# splits checkpoint (register_shard, tune_registration) do not show in a dry run from an
# empty folder. PCA, the mean shape and ICP are numpy: their jobs ask for none.
GPU_RULES = {"train_prior", "prior_quality", "error_floors", "scans", "register_shard",
             "register_scans", "tune_registration", "train_synorim", "infer_coarse",
             "tune_coarse", "train_baseline", "run_baseline"}


def dry_run_gpus(config: str, gpus: int, *extra: str) -> dict[str, set[int]]:
    """rule -> the `gpu` values its jobs ask for, in a dry run of `config` in an empty
    working directory (a finished run in the checkout would plan no jobs)."""
    env = {**os.environ, "CLOTHREG_GPUS": str(gpus)}
    with tempfile.TemporaryDirectory() as workdir:
        done = subprocess.run(
            [str(SNAKEMAKE), "-s", str(REPO / "Snakefile"), "-d", workdir, "-n", "--nolock",
             *extra, "--configfile", str(REPO / config)],
            cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    asked: dict[str, set[int]] = {}
    rule = None
    for line in done.stdout.splitlines():
        if match := re.match(r"(?:local)?rule (\w+):", line):
            rule = match.group(1)
        elif line.strip().startswith("resources:") and rule:
            gpu = re.search(r"\bgpu=(\d+)", line)
            asked.setdefault(rule, set()).add(int(gpu.group(1)) if gpu else 0)
    assert asked, done.stdout[-2000:]
    return asked


def gpu_rules(asked: dict[str, set[int]]) -> set[str]:
    return {rule for rule, values in asked.items() if any(values)}


@pytest.fixture(scope="module")
def paper_slurm() -> dict[str, set[int]]:
    if not SNAKEMAKE.exists():
        pytest.skip("snakemake is not installed beside this Python")
    return dry_run_gpus("config/paper.yaml", 0, "--profile", "profiles/slurm")


def test_paper_on_slurm_asks_gpus_for_exactly_the_gpu_rules(paper_slurm):
    asked = paper_slurm
    assert {"train_prior", "prior_quality", "scans", "error_floors", "train_synorim",
            "train_baseline", "run_baseline"} <= set(asked)
    assert gpu_rules(asked) == GPU_RULES & set(asked)
    # numpy-only jobs of GPU rules (PCA, the mean shape, ICP) ask for none
    assert asked["train_baseline"] == {0, 1} and asked["run_baseline"] == {0, 1}


def test_cpu_run_asks_no_gpu_and_auto_follows_the_machine():
    if not SNAKEMAKE.exists():
        pytest.skip("snakemake is not installed beside this Python")
    assert gpu_rules(dry_run_gpus("config/smoke.yaml", 0)) == set()
    # the smoke prior's device is `auto`: on a machine with a GPU its training takes one
    with_gpu = gpu_rules(dry_run_gpus("config/smoke.yaml", 1))
    assert "train_prior" in with_gpu
    assert with_gpu <= GPU_RULES


def test_slurm_profile_leaves_gpus_to_the_rules():
    profile = yaml.safe_load(PROFILE.read_text())
    listed = {rule: spec for rule, spec in profile["set-resources"].items() if "gpu" in spec}
    assert listed == {}, f"the profile asks GPUs for {sorted(listed)}: the rules decide that"
    assert "gpu" not in profile.get("default-resources", {})


@pytest.mark.parametrize("gpus, device, asked", [
    ("0", "cpu", 0), ("2", "cpu", 0), ("0", "cuda", 1), ("0", "cuda:1", 1),
    ("0", "auto", 0), ("2", "auto", 1), ("1", "mps", 0)])
def test_gpus_for_follows_the_device_and_the_machine(monkeypatch, gpus, device, asked):
    from clothreg.gpus import gpus_for, gpus_here

    monkeypatch.setenv("CLOTHREG_GPUS", gpus)
    gpus_here.cache_clear()
    try:
        assert gpus_here() == int(gpus)
        assert gpus_for(device) == asked
    finally:
        gpus_here.cache_clear()


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="a GPU is here")
def test_bench_gpu_stops_in_one_line_without_a_gpu():
    done = subprocess.run([sys.executable, "-m", "benchmarks.gpu"], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert done.stdout == ""
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert "no CUDA GPU" in done.stderr and "--device cpu" in done.stderr


def test_a_gpu_count_that_is_not_a_number_is_refused_in_one_line(monkeypatch):
    from clothreg.errors import ConfigError
    from clothreg.gpus import gpus_here

    monkeypatch.setenv("CLOTHREG_GPUS", "two")
    gpus_here.cache_clear()
    try:
        with pytest.raises(ConfigError, match="CLOTHREG_GPUS='two': expected a number"):
            gpus_here()
    finally:
        gpus_here.cache_clear()
