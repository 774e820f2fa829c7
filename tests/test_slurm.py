"""Reproducible reruns and cluster execution of the whole workflow.

Three runs of the smoke config (``config/smoke.yaml``), each in its own temporary working
directory, are shared by the tests of this module:

- ``local_run``: a plain local run (``--cores 2``);
- ``resumed_run``: a local run SIGKILLed (the whole process group) while a job runs,
  unlocked and resumed with ``--rerun-incomplete``;
- ``slurm_run``: a run through ``profiles/slurm`` on a one-node SLURM cluster started on
  localhost by ``tests/slurm/cluster.sh`` (Debian's slurmctld/slurmd/munge, installed
  when missing), of one garment's Table-2 chain (simulation to every method's metrics,
  grouped jobs and the splits checkpoint included): every SLURM job pays its own
  Snakemake start and the status polls, so the whole DAG through the queue took 3-4x the
  local run and most of CI's time limit. Skipped, with the reason, where SLURM daemons
  cannot run.

The same seed must give the same outputs: local and resumed bit for bit; SLURM within
float tolerance (another process layout). When the smoke config cannot build its DAG yet
(a stage still missing), a tiny ingested sequence stands in for it, and says so.
"""

from __future__ import annotations

import base64
import html
import io
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from clothreg.compare.outputs import VOLATILE_KEY, Tolerance, diff_outputs

REPO = Path(__file__).resolve().parents[1]
CLUSTER = REPO / "tests" / "slurm" / "cluster.sh"
SMOKE = REPO / "config" / "smoke.yaml"
PROFILE = REPO / "profiles" / "slurm"
# SLURM jobs may lay out threads differently from the local run: floats within this.
SLURM_TOLERANCE = Tolerance(rtol=1e-4, atol=1e-5, pixel=2)
RUN_TIMEOUT = 900
WRITE_HOOK = REPO / "tests" / "hooks"
WRITE_LOG = "writes.log"
# Through SLURM every job waits for submission and the queue's polls, on a 2-core node.
SLURM_RUN_TIMEOUT = 2400

# Whole-workflow runs take minutes each: outside the default suite, run by
# `make test-slurm` (which .ci/run calls after `make test`).
E2E = os.environ.get("CLOTHREG_E2E") == "1"
pytestmark = [pytest.mark.slow, pytest.mark.skipif(
    not E2E, reason="whole-workflow runs (minutes): `make test-slurm` (CLOTHREG_E2E=1)")]


@dataclass
class Case:
    """What to run: a config file, its run name and explicit targets (none = rule all)."""

    config: Path
    run: str
    targets: list[str] = field(default_factory=list)
    note: str = ""
    slurm_targets: list[str] | None = None  # None: the same as targets

    def through_slurm(self) -> Case:
        """The case the SLURM run builds (a subset of the local runs' DAG)."""
        if self.slurm_targets is None:
            return self
        return Case(self.config, self.run, self.slurm_targets, self.note)

    def results(self, work: Path) -> Path:
        return work / "results" / self.run


def snakemake_cmd(work: Path, case: Case, *extra: str) -> list[str]:
    return [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "-d", str(work),
            "--configfile", str(case.config), *extra, *case.targets]


def run_env(**extra: str) -> dict[str, str]:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
           "PYOPENGL_PLATFORM": "osmesa", "MLFLOW_TRACKING_URI": ""}
    env.pop("CLOTHREG_RUN", None)
    env.pop("CLOTHREG_RESULTS", None)
    env.update(extra)
    return env


def run(cmd: list[str], log: Path, env: dict | None = None, timeout: int = RUN_TIMEOUT):
    with open(log, "a") as out:
        out.write(f"\n$ {' '.join(cmd)}\n")
        out.flush()
        result = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT, text=True,
                                env=env or run_env(), timeout=timeout)
    return result.returncode


def tail(log: Path, lines: int = 60) -> str:
    return "\n".join(log.read_text(errors="replace").splitlines()[-lines:])


def tiny_case(work: Path, reason: str) -> Case:
    """A tiny ingested sequence (ingest -> normalize), for when the smoke DAG cannot build."""
    import trimesh
    from conftest import deforming_sequence, grid_template

    from clothreg.io.obj import write_obj

    template = grid_template(10)
    write_obj(work / "template.obj", template.vertices, template.faces, template.uvs,
              template.face_wedges)
    (work / "frames").mkdir()
    rng = np.random.default_rng(0)
    for i, verts in enumerate(deforming_sequence(template, n_frames=6)):
        moved = verts + rng.normal(scale=100.0, size=3)
        trimesh.Trimesh(moved, template.faces, process=False).export(work / "frames" / f"{i}.ply")
    config = {"run": "tiny", "seed": 0, "garments": {
        name: {"source": "ingest", "frames": str(work / "frames"),
               "template": str(work / "template.obj")} for name in ("grid_a", "grid_b")}}
    (work / "tiny.yaml").write_text(yaml.safe_dump(config))
    targets = [f"results/tiny/normalized/{g}/meta.json" for g in ("grid_a", "grid_b")]
    return Case(work / "tiny.yaml", "tiny", targets, note=f"tiny ingest config ({reason})")


def smoke_case(garment: str = "skirt1") -> Case:
    """The smoke config (rule all); through SLURM, every evaluated method on ``garment``."""
    config = yaml.safe_load(SMOKE.read_text())
    run_name = config["run"]
    methods = config["evaluation"]["methods"]
    slurm_targets = [f"results/{run_name}/metrics/{method}/{garment}.parquet"
                     for method in methods]
    return Case(SMOKE, run_name, slurm_targets=slurm_targets)


@pytest.fixture(scope="module")
def case(tmp_path_factory) -> Case:
    if os.environ.get("CLOTHREG_E2E_CASE") == "tiny":  # a quick check of the machinery
        return tiny_case(tmp_path_factory.mktemp("tiny_inputs"), "CLOTHREG_E2E_CASE=tiny")
    work = tmp_path_factory.mktemp("dry")
    dry = subprocess.run(snakemake_cmd(work, Case(SMOKE, "smoke"), "-n", "-q"),
                         capture_output=True, text=True, env=run_env(), timeout=300)
    if dry.returncode == 0:
        return smoke_case()
    reason = (dry.stdout + dry.stderr).strip().splitlines()[-1:] or ["?"]
    warnings.warn(f"smoke config does not build its DAG ({reason[0]}); testing a tiny "
                  "ingest config instead", stacklevel=1)
    return tiny_case(tmp_path_factory.mktemp("tiny_inputs"), reason[0])


@pytest.fixture(scope="module")
def local_run(case, tmp_path_factory) -> Path:
    """The plain run; every job's renames and folder creations logged, in order, by
    tests/hooks/sitecustomize.py (to ``writes.log``)."""
    work = tmp_path_factory.mktemp("local")
    log = work / "snakemake.log"
    python_path = os.pathsep.join(filter(None, [str(WRITE_HOOK), os.environ.get("PYTHONPATH")]))
    env = run_env(PYTHONPATH=python_path, CLOTHREG_TEST_WRITE_LOG=str(work / WRITE_LOG))
    code = run(snakemake_cmd(work, case, "--cores", "2"), log, env=env)
    assert code == 0, tail(log)
    return work


def job_outputs(work: Path, case: Case) -> tuple[dict[str, list[Path]], set[Path]]:
    """Every job's outputs (by its log file: one per job) and the files some job reads, from
    Snakemake's detailed summary of a finished run."""
    listing = subprocess.run(snakemake_cmd(work, case, "--detailed-summary"),
                             capture_output=True, text=True, env=run_env(), timeout=300)
    assert listing.returncode == 0, listing.stderr[-3000:]
    summary = pd.read_csv(io.StringIO(listing.stdout), sep="\t", dtype=str).fillna("")
    read = {work / f for files in summary["input-file(s)"] for f in files.split(",") if f}
    jobs: dict[str, list[Path]] = {}
    for output, rule, log in zip(summary["output_file"], summary["rule"],
                                 summary["log-file(s)"], strict=True):
        jobs.setdefault(f"{rule} ({log})", []).append(work / output)
    return jobs, read


def requested_files(work: Path, case: Case) -> set[Path]:
    """What the run's targets ask for: the inputs of its target rules (those without
    outputs, such as ``all``) and its file targets, from a dry run that forces them."""
    rules = [t for t in case.targets if "/" not in t]
    requested = {work / t for t in case.targets if "/" in t}
    if case.targets and not rules:  # file targets only: no target rule to ask
        return requested
    dry = subprocess.run([*snakemake_cmd(work, case, "-n"), "--forcerun", *(rules or ["all"])],
                         capture_output=True, text=True, env=run_env(), timeout=300)
    assert dry.returncode == 0, dry.stderr[-3000:]
    for job in re.split(r"\n(?=(?:local)?rule \w+:)", dry.stdout + dry.stderr):
        inputs = re.search(r"\n\s+input: (.+)", job)
        if inputs and not re.search(r"\n\s+output: ", job):
            requested |= {work / f for f in inputs.group(1).split(", ")}
    assert requested, "the dry run named no target rule's inputs"
    return requested


def write_order_problems(work: Path, case: Case) -> list[str]:
    """Outputs whose writing would let a killed job pass for finished.

    Snakemake decides from what is on disk whether to rerun a job, and after a kill its
    --rerun-incomplete check misses the jobs it adds behind a checkpoint (here: everything
    after the splits). Such a job is rerun only if an output another job reads is missing,
    so: every output appears by a rename (clothreg.atomic), the outputs others read are
    the job's last writes, and none of those is a folder that exists before it is full."""
    jobs, read = job_outputs(work, case)
    read |= requested_files(work, case)  # a job the targets alone read is checked too
    renamed: dict[Path, list[int]] = {}
    made = set()
    for i, line in enumerate((work / WRITE_LOG).read_text().splitlines()):
        kind, path = line.split("\t")
        if kind == "rename":
            renamed.setdefault(Path(path), []).append(i)
        else:
            made.add(Path(path))

    def writes_of(output: Path) -> list[int]:  # the output, a file in it, or a folder around it
        return sorted(i for path, at in renamed.items()
                      if path == output or output in path.parents or path in output.parents
                      for i in at)

    problems = []
    for job, outputs in jobs.items():
        writes = {out: writes_of(out) for out in outputs}
        problems += [f"{job}: {out.name} is not written by a rename" for out in outputs
                     if not writes[out]]
        problems += [f"{job}: {out.name} is a folder others read that exists before it is "
                     "full" for out in outputs if out in read and out in made]
        needed = [writes[out][0] for out in outputs if out in read and writes[out]]
        if needed:
            problems += [f"{job}: {out.name} is written after the outputs others read"
                         for out in outputs if writes[out] and writes[out][-1] > max(needed)]
    return problems


def progress(log: Path) -> tuple[int, int]:
    """(done, total) from Snakemake's last 'N of M steps' line."""
    found = re.findall(r"(\d+) of (\d+) steps", log.read_text(errors="replace"))
    return tuple(map(int, found[-1])) if found else (0, 0)


def incomplete_outputs(work: Path) -> list[str]:
    """Outputs Snakemake has marked incomplete (their job started, not finished)."""
    marks = work / ".snakemake" / "incomplete"
    if not marks.is_dir():
        return []
    names = []
    for mark in marks.iterdir():
        try:
            names.append(base64.b64decode(mark.name).decode())
        except ValueError:  # not a marker
            continue
    return sorted(names)


def running_jobs(work: Path) -> int:
    return len(incomplete_outputs(work))


@pytest.fixture(scope="module")
def resumed_run(case, tmp_path_factory) -> dict:
    """A run killed with SIGKILL in the middle (a job running), then resumed."""
    work = tmp_path_factory.mktemp("resumed")
    log = work / "snakemake.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(snakemake_cmd(work, case, "--cores", "2"), stdout=out,
                                stderr=subprocess.STDOUT, env=run_env(), start_new_session=True)
    deadline = time.monotonic() + RUN_TIMEOUT
    killed_at = None
    while proc.poll() is None and time.monotonic() < deadline:
        done, total = progress(log)
        # "In the middle": past a third of the jobs (the first job for a tiny DAG), with
        # a job running right now.
        if total and done >= max(1, total // 3) and running_jobs(work):
            time.sleep(0.5)
            killed_at = progress(log)
            os.killpg(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.2)
    proc.wait(timeout=60)
    assert killed_at is not None, "the run ended before it could be killed:\n" + tail(log)
    interrupted = incomplete_outputs(work)
    assert interrupted, "the kill left no incomplete job behind"
    # Outputs are written atomically: one that exists was finished by its job before the
    # kill came (the job was past its last write), with its content and mtime final.
    written = {out: (work / out).stat().st_mtime_ns for out in interrupted
               if (work / out).exists()}
    killed_log_size = log.stat().st_size
    # A killed Snakemake leaves its lock: the user's way back is --unlock, then resume.
    assert run(snakemake_cmd(work, case, "--unlock"), log) == 0, tail(log)
    code = run(snakemake_cmd(work, case, "--cores", "2", "--rerun-incomplete"), log)
    assert code == 0, tail(log)
    return {"work": work, "killed_at": killed_at, "log": log, "offset": killed_log_size,
            "interrupted": interrupted, "written": written}


@pytest.fixture(scope="module")
def slurm_cluster(tmp_path_factory):
    """A one-node SLURM cluster on localhost for the module; stopped afterwards."""
    if sys.platform != "linux":
        pytest.skip("the SLURM test cluster needs Linux")
    # Short path: munge's unix socket lives there.
    state = Path(tmp_path_factory.mktemp("slurm"))
    env = {**os.environ, "MIN_MEM_MB": str(max_profile_mem_mb() * 2)}
    try:
        start = subprocess.run(["bash", str(CLUSTER), "start", str(state)], capture_output=True,
                               text=True, env=env, timeout=600)
    except subprocess.TimeoutExpired:
        subprocess.run(["bash", str(CLUSTER), "stop", str(state)], timeout=120)
        pytest.skip("starting the SLURM test cluster took over 10 minutes")
    if start.returncode == 77:
        pytest.skip(start.stderr.strip().splitlines()[-1])
    if start.returncode != 0:
        subprocess.run(["bash", str(CLUSTER), "stop", str(state)], timeout=120)
        pytest.fail(f"cluster.sh start failed:\n{start.stdout}\n{start.stderr}")
    conf = re.search(r"SLURM_CONF=(\S+)", start.stdout).group(1)
    yield {"SLURM_CONF": conf, "state": state}
    subprocess.run(["bash", str(CLUSTER), "stop", str(state)], timeout=120)


def max_profile_mem_mb() -> int:
    """Largest first-attempt memory request of the slurm profile (the test node declares it)."""
    profile = yaml.safe_load((PROFILE / "config.yaml").read_text())
    requests = [profile["default-resources"]["mem_mb"]]
    requests += [r["mem_mb"] for r in profile["set-resources"].values() if "mem_mb" in r]
    return max(int(eval(str(r), {}, {"attempt": 1})) for r in requests)


@pytest.fixture(scope="module")
def slurm_run(case, slurm_cluster, tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("slurm_run")
    log = work / "snakemake.log"
    # The profile unchanged; only how many jobs this small machine takes at once, and how
    # often the one-node test cluster is polled (its jobs take seconds, not hours).
    cmd = snakemake_cmd(work, case.through_slurm(), "--profile", str(PROFILE), "--jobs", "2",
                        "--slurm-init-seconds-before-status-checks", "2",
                        "--seconds-between-status-checks", "2",
                        "--slurm-keep-successful-logs")
    code = run(cmd, log, env=run_env(SLURM_CONF=slurm_cluster["SLURM_CONF"]),
               timeout=SLURM_RUN_TIMEOUT)
    assert code == 0, tail(log) + "\n" + slurm_logs(work)
    return work


def slurm_logs(work: Path) -> str:
    logs = sorted((work / ".snakemake" / "slurm_logs").rglob("*.log"))
    return "\n".join(f"--- {p}\n{tail(p, 15)}" for p in logs[-3:])


def metrics_table(results: Path) -> pd.DataFrame | None:
    """The per-frame metrics, without the timing columns (they measure the machine)."""
    path = results / "metrics" / "frames.parquet"
    if not path.is_file():
        return None
    table = pd.read_parquet(path)
    return table[[c for c in table.columns if not VOLATILE_KEY.search(c)]]


# --------------------------------------------------------------------------- tests
def test_case_is_the_smoke_config_or_says_why(case):
    if case.run != "smoke":
        pytest.skip(f"ran {case.note}")
    assert case.config == SMOKE


def test_resumed_run_completes_and_reruns_the_killed_job(case, resumed_run):
    work, log = resumed_run["work"], resumed_run["log"]
    done, total = resumed_run["killed_at"]
    assert total > 0 and done < total
    # The resumed run reran the job(s) the kill interrupted in the middle: their outputs
    # exist now, and their incomplete marks are gone. (Outputs are written atomically, so
    # Snakemake sees such a job's outputs as missing.)
    resumed = log.read_text()[resumed_run["offset"]:]
    written = resumed_run["written"]
    unfinished = [out for out in resumed_run["interrupted"] if out not in written]
    for output in unfinished:
        assert (work / output).exists(), output
        assert output in resumed, f"{output} was not rebuilt by the resumed run"
    assert not set(unfinished) & set(incomplete_outputs(work))
    # A job killed after its last write left final outputs. Snakemake checks incomplete
    # marks only for the jobs it knows before re-evaluating checkpoints
    # (snakemake.dag.DAG.check_incomplete), so past a checkpoint it keeps such outputs
    # and their marks: they must be the very files the job wrote, untouched since.
    for output in incomplete_outputs(work):
        assert output in written, f"{output} is still marked incomplete"
        assert (work / output).stat().st_mtime_ns == written[output], output
    if unfinished:
        assert re.search(r"(Incomplete|Missing) output files", resumed)
    results = case.results(work)
    for target in case.targets:
        assert (work / target).is_file()
    assert results.is_dir() and any(results.rglob("*.parquet"))


def test_a_killed_job_leaves_what_others_read_missing(case, local_run):
    """Whatever job a kill interrupts is rerun on resume: checked for every job of the
    run from the order of its writes (see write_order_problems)."""
    problems = write_order_problems(local_run, case)
    assert problems == [], "\n".join(problems[:30])


def test_same_seed_same_outputs_after_kill_and_resume(case, local_run, resumed_run):
    """An independent run of the same config and seed, killed and resumed, gives the same
    outputs, bit for bit, as an uninterrupted one (metrics tables included)."""
    a, b = case.results(local_run), case.results(resumed_run["work"])
    diffs = diff_outputs(a, b)
    assert diffs == [], "\n".join(diffs[:30])
    table_a, table_b = metrics_table(a), metrics_table(b)
    if table_a is not None:
        pd.testing.assert_frame_equal(table_a, table_b)


def test_slurm_run_matches_local_run(case, local_run, slurm_run):
    """Every output the SLURM run made is the local run's, within float tolerance; it
    made all its targets and nothing the local run lacks."""
    a, b = case.results(local_run), case.results(slurm_run)
    for target in case.through_slurm().targets:
        assert (slurm_run / target).is_file(), target
    diffs = diff_outputs(a, b, SLURM_TOLERANCE)
    if case.slurm_targets is not None:  # a subset of the DAG: the rest is only local
        diffs = [d for d in diffs if not d.endswith(f": only in {a}")]
    assert diffs == [], "\n".join(diffs[:30])
    table_a, table_b = metrics_table(a), metrics_table(b)
    if table_a is not None and table_b is not None:
        numeric = table_a.select_dtypes("number").columns
        np.testing.assert_allclose(table_b[numeric].to_numpy(float),
                                   table_a[numeric].to_numpy(float), rtol=1e-4, atol=1e-5)


def test_slurm_jobs_ran_on_the_cluster(slurm_run):
    logs = list((slurm_run / ".snakemake" / "slurm_logs").rglob("*.log"))
    assert logs, "no SLURM job logs: nothing ran through sbatch"
    # Small per-garment rules went as group jobs (profiles/slurm `groups`).
    assert any(p.parent.name.startswith("group_") or "group_" in str(p) for p in logs), \
        sorted({p.parent.name for p in logs})


def test_compare_cli_on_two_smoke_runs(case, local_run, resumed_run, capsys):
    from clothreg.cli import main
    from clothreg.compare.runs import compare_runs, comparison_table

    uri_a = f"sqlite:///{case.results(local_run) / 'mlflow.db'}"
    uri_b = f"sqlite:///{case.results(resumed_run['work']) / 'mlflow.db'}"
    assert main(["compare", case.run, case.run, "--tracking-uri", uri_a,
                 "--tracking-uri-b", uri_b]) == 0
    out = capsys.readouterr().out
    garments = yaml.safe_load(case.config.read_text())["garments"]
    assert out.count("== normalize / ") == len(garments)
    assert "only in" not in out

    pairs, only_a, only_b = compare_runs(case.run, case.run, uri_a, uri_b)
    assert not only_a and not only_b
    assert {a.stage for a, _ in pairs} >= {"normalize"}
    table = comparison_table(pairs)
    metrics = table[(table.kind == "metric")
                    & ~table.name.map(lambda n: bool(VOLATILE_KEY.search(n)))]
    assert len(metrics) > 0
    # Same seed, same metrics in every stage (timings left out: they differ by nature).
    mismatch = metrics[~np.isclose(metrics.a.astype(float), metrics.b.astype(float),
                                   rtol=0, atol=0, equal_nan=True)]
    assert mismatch.empty, mismatch.to_string()


def test_the_runs_failed_fits_are_flagged(case, local_run):
    """Every frame of every row carries its fit check against the clean scan. The smoke
    prior (40 training steps) does not fit its scans (docs/registration.md), so every one
    of ours' frames is flagged, and each of its cells says so, with the rule below."""
    if case.run != "smoke":
        pytest.skip(f"ran {case.note}")
    metrics = case.results(local_run) / "metrics"
    frames = pd.read_parquet(metrics / "frames.parquet")
    assert frames[["p2p_rms_mm", "within_5mm", "extent_ratio"]].notna().all().all()
    assert (frames["failed"] == (frames["problem"] != "")).all()
    assert frames.loc[frames["method"] == "ours", "failed"].all()
    lines = (metrics / "summary.md").read_text().splitlines()
    ours = next(line for line in lines if line.startswith("| ours |"))
    cells = frames[frames["method"] == "ours"].groupby(["garment", "split"]).size()
    assert [f"({n} failed)" in ours for n in cells] == [True] * len(cells) and len(cells) == 4
    assert any("failed the fit rule" in line for line in lines)


def test_a_users_file_in_an_output_folder_stops_a_rerun(case, local_run, tmp_path):
    """Snakemake deletes a job's folder output whole before it reruns the job: one that
    holds a file of the user's (notes in the bundle) stops the run first, in one line,
    and the file is kept."""
    if case.run != "smoke":
        pytest.skip(f"ran {case.note}")
    work = tmp_path / "work"
    shutil.copytree(local_run, work, symlinks=True)
    bundle = case.results(work) / "bundles" / "tshirt1.clothreg"
    (bundle / "notes.txt").write_text("mine")
    log = tmp_path / "rerun.log"
    command = snakemake_cmd(work, case, "--cores", "1", "--forcerun=export_model",
                            str(bundle.relative_to(work)))
    assert run(command, log) == 1, tail(log)
    named = [line for line in log.read_text().splitlines() if "notes.txt" in line]
    assert len(named) == 1 and "which clothreg did not write" in named[0], tail(log)
    assert (bundle / "notes.txt").read_text() == "mine"


def test_report_opens_on_the_results_table(case, local_run, tmp_path):
    """The smoke run's report, rendered by a real browser, shows the summary table on its
    first page, outside the page's scripts (where it sits before rendering)."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("no headless browser (Debian: apt-get install chromium)")
    summary = case.results(local_run) / "metrics" / "summary.md"
    if not summary.is_file():
        pytest.skip(f"ran {case.note}: no summary table")
    report, log = tmp_path / "report.html", tmp_path / "report.log"
    command = snakemake_cmd(local_run, case, "--cores", "1", "--nolock", "--report", str(report))
    assert run(command, log) == 0, tail(log)
    page = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu",
                           "--virtual-time-budget=20000", "--dump-dom", report.as_uri()],
                          capture_output=True, text=True, timeout=300)
    assert page.returncode == 0, page.stderr[-2000:]
    rendered = re.sub(r"<script\b.*?</script>", "", page.stdout, flags=re.S)
    ours = next(line for line in summary.read_text().splitlines() if line.startswith("| ours"))
    assert html.escape(ours, quote=False) in rendered
