"""The Snakemake workflow: every config parses and lints; a tiny ingest run end to end."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from conftest import deforming_sequence, grid_template

from clothreg.io.obj import write_obj

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile")]
CONFIGS = ["config", "smoke", "full", "paper"]


def snakemake(*args: str, cwd: Path = REPO, env: dict | None = None):
    full_env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
                **(env or {})}
    return subprocess.run([*SNAKEMAKE, *args], cwd=cwd, capture_output=True, text=True,
                          env=full_env, timeout=600)


@pytest.mark.parametrize("name", CONFIGS)
def test_dry_run_builds_dag(name):
    result = snakemake("-n", "-q", "--configfile", f"config/{name}.yaml")
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.parametrize("name", CONFIGS)
def test_lint_is_clean(name):
    result = snakemake("--lint", "--configfile", f"config/{name}.yaml")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Congratulations" in result.stdout + result.stderr


def test_smoke_config_schedules_every_study(tmp_path):
    """`snakemake noise table3 seams prediction` builds its DAG at smoke scale; the noise
    study registers on the noisy scans, a config that names no rows says so."""
    result = snakemake("noise", "table3", "seams", "prediction", "-n", "--nolock",
                       "-d", str(tmp_path / "run"), "--configfile",
                       str(REPO / "config/smoke.yaml"))
    out = result.stdout + result.stderr
    assert result.returncode == 0, out
    for study in ("noise", "table3", "seams", "prediction"):
        assert f"results/smoke/metrics/{study}.md" in out and f"study={study}" in out
    assert "results/smoke/metrics/ours@gaussian_2/tshirt1.parquet" in out
    for study in ("prediction", "seams"):  # rendered beside the ground truth too
        assert f"output: results/smoke/figures/{study}_tshirt1_renders.png" in out
    assert "output: results/smoke/baselines/lap_reg/tshirt1/test_gaussian_2.npz" in out
    demo = snakemake("seams", "-n", "--nolock", "-d", str(tmp_path / "demo"), "--configfile",
                     str(REPO / "config/config.yaml"))
    assert demo.returncode != 0
    assert "the seams target: this config names no rows (experiments/seams)" in \
        demo.stdout + demo.stderr


def test_smoke_config_schedules_the_cross_subject_study(tmp_path):
    """`snakemake cross_subject`: a fold garment per subject, with its own split table,
    scans and models on its garment's frames; a garment of one subject is refused."""
    result = snakemake("cross_subject", "-n", "--nolock", "-d", str(tmp_path / "run"),
                       "--configfile", str(REPO / "config/smoke.yaml"))
    out = result.stdout + result.stderr
    assert result.returncode == 0, out
    for fold in ("tshirt1-fold0", "tshirt1-fold1"):
        assert f"output: results/smoke/splits/{fold}.parquet" in out
        assert f"output: results/smoke/models/{fold}/synorim/model.safetensors" in out
        assert f"output: results/smoke/metrics/lap_reg/{fold}.parquet" in out
        assert (f"--normalized results/smoke/normalized/tshirt1 --splits "
                f"results/smoke/splits/{fold}.parquet") in out  # its garment's frames
    assert "tshirt1-fold2" not in out and "skirt1-fold" not in out
    assert "results/smoke/metrics/cross_subject.md" in out and "study=cross_subject" in out
    # only tshirt1 lists a second subject (garments/tshirt1/subjects)
    assert '"subjects": ["subject_00", "subject_01"]' in out
    skirt = snakemake("results/smoke/data/skirt1/meta.json", "-n", "--nolock", "-d",
                      str(tmp_path / "run"), "--configfile", str(REPO / "config/smoke.yaml"))
    assert skirt.returncode == 0, skirt.stdout + skirt.stderr
    assert '"subjects": ["subject_00"]' in skirt.stdout + skirt.stderr
    config = yaml.safe_load((REPO / "config" / "smoke.yaml").read_text())
    config["garments"]["tshirt1"]["subjects"] = ["subject_00"]
    (tmp_path / "one.yaml").write_text(yaml.safe_dump(config))
    refused = snakemake("cross_subject", "-n", "--nolock", "-d", str(tmp_path / "run"),
                        "--configfile", str(tmp_path / "one.yaml"))
    assert refused.returncode != 0
    assert ("invalid config: experiments/cross_subject: tshirt1 has 1 subject "
            "(garments/tshirt1/subjects); the cross-subject study needs at least 2\n") in \
        refused.stdout + refused.stderr


def test_paper_tables_of_the_full_config(tmp_path):
    """`snakemake paper_tables` (config/full.yaml): Table 2 on every garment, Table 4 and
    the studies on T-shirt 1, the cross-subject folds on its four subjects."""
    result = snakemake("paper_tables", "-n", "--nolock", "-d", str(tmp_path / "run"),
                       "--configfile", str(REPO / "config/full.yaml"))
    out = result.stdout + result.stderr
    assert result.returncode == 0, out
    for table in ("table2/summary.md", "table4/summary.md", "noise.md", "table3.md",
                  "seams.md", "prediction.md", "cross_subject.md", "summary.md", "floors.md"):
        assert f"results/full/metrics/{table}" in out, table
    for garment in ("tshirt1", "tshirt2", "skirt1", "skirt2"):
        assert f"output: results/full/metrics/3dcoded/{garment}.parquet" in out
    assert "output: results/full/metrics/pca_kp50/tshirt1.parquet" in out
    assert "pca_kp50/skirt2" not in out
    assert "tshirt1-fold3" in out and "tshirt1-fold4" not in out and "tshirt2-fold" not in out
    demo = snakemake("paper_tables", "-n", "--nolock", "-d", str(tmp_path / "demo"),
                     "--configfile", str(REPO / "config/config.yaml"))
    assert demo.returncode != 0
    assert "this config names no rows" in demo.stdout + demo.stderr


def test_invalid_config_stops_with_the_key(tmp_path):
    config = yaml.safe_load((REPO / "config" / "smoke.yaml").read_text())
    config["normalize"]["max_itre"] = 3
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(config))
    result = snakemake("-n", "--configfile", str(tmp_path / "bad.yaml"))
    out = result.stdout + result.stderr
    assert result.returncode != 0
    # one line names the file and the key, not Snakemake's dump of the schema
    named = [line for line in out.splitlines() if "max_itre" in line]
    assert len(named) == 1 and str(tmp_path / "bad.yaml") in named[0], out
    assert "invalid config: normalize: Additional properties" in named[0]
    assert len(out.splitlines()) < 10, out


@pytest.fixture(scope="module")
def ingest_run(tmp_path_factory):
    """ingest -> normalize of a tiny generated sequence, through Snakemake."""
    work = tmp_path_factory.mktemp("workflow")
    template = grid_template(10)
    write_obj(work / "template.obj", template.vertices, template.faces, template.uvs,
              template.face_wedges)
    (work / "frames").mkdir()
    rng = np.random.default_rng(0)
    for i, verts in enumerate(deforming_sequence(template, n_frames=4)):
        moved = verts + rng.normal(scale=100.0, size=3)
        trimesh.Trimesh(moved, template.faces, process=False).export(work / "frames" / f"{i}.ply")
    config = {"run": "tiny", "garments": {"grid": {
        "source": "ingest", "frames": str(work / "frames"),
        "template": str(work / "template.obj")}}}
    (work / "tiny.yaml").write_text(yaml.safe_dump(config))
    targets = ["results/tiny/normalized/grid/meta.json"]
    result = snakemake("--cores", "2", "--configfile", str(work / "tiny.yaml"), "-d", str(work),
                       *targets, env={"MLFLOW_TRACKING_URI": ""})
    assert result.returncode == 0, result.stdout + result.stderr
    return work, template


def test_ingest_and_normalize_rules(ingest_run):
    from clothreg.dataset import load_garment
    from clothreg.procrustes import apply_rigid, load_transforms

    work, template = ingest_run
    data = load_garment(work / "results/tiny/data/grid")
    norm = load_garment(work / "results/tiny/normalized/grid")
    assert norm.template.n_wedges == template.n_wedges
    rotations, translations = load_transforms(work / "results/tiny/normalized/grid")
    back = apply_rigid(np.asarray(norm.vertices, dtype=np.float64), rotations, translations)
    assert np.abs(back - data.vertices).max() < 1e-2  # float32 storage of ~1e3 mm values
    np.testing.assert_allclose(norm.vertices.mean(axis=0), norm.template.vertices, atol=1e-2)


def test_train_frames_join_the_garments_training_set(tmp_path):
    """A garment's train_frames (an ingest garment) go through ingest, join its normalize
    job and are training frames of its split table; that garment gets no chain of its own."""
    from clothreg.dataset import load_garment
    from clothreg.splits import TRAINING_CAPTURE, load_splits

    template = grid_template(10)
    write_obj(tmp_path / "template.obj", template.vertices, template.faces, template.uvs,
              template.face_wedges)
    for folder, seed in (("frames", 0), ("registered", 5)):
        (tmp_path / folder).mkdir()
        for i, verts in enumerate(deforming_sequence(template, n_frames=4, seed=seed)):
            trimesh.Trimesh(verts + 50.0 * seed, template.faces, process=False).export(
                tmp_path / folder / f"{i}.ply")
    garment = {"source": "ingest", "template": str(tmp_path / "template.obj")}
    config = {"run": "mixed", "splits": {"stride": 2},
              "garments": {"grid": {**garment, "frames": str(tmp_path / "frames"),
                                    "train_frames": "reg"},
                           "reg": {**garment, "frames": str(tmp_path / "registered")}}}
    (tmp_path / "mixed.yaml").write_text(yaml.safe_dump(config))
    targets = ["results/mixed/normalized/grid/meta.json", "results/mixed/splits/grid.parquet"]
    result = snakemake("--cores", "2", "--configfile", str(tmp_path / "mixed.yaml"),
                       "-d", str(tmp_path), *targets, env={"MLFLOW_TRACKING_URI": ""})
    assert result.returncode == 0, result.stdout + result.stderr
    normalized = load_garment(tmp_path / "results/mixed/normalized/grid")
    assert normalized.frames[TRAINING_CAPTURE].tolist() == [False] * 4 + [True] * 4
    split_of = load_splits(tmp_path / "results/mixed/splits/grid.parquet").set_index("frame")
    assert (split_of.loc[[4, 5, 6, 7], "split"] == "train").all()
    assert (split_of.loc[[0, 1, 2, 3], "split"] != "train").any()
    planned = snakemake("-n", "--configfile", str(tmp_path / "mixed.yaml"), "-d", str(tmp_path))
    assert planned.returncode == 0, planned.stdout + planned.stderr
    assert normalized.meta["training_capture"]["frames"] == 4
    assert "normalized/reg" not in planned.stdout and "models/reg" not in planned.stdout


def test_stages_are_tracked_in_mlflow(ingest_run):
    import mlflow

    work, _ = ingest_run
    mlflow.set_tracking_uri(f"sqlite:///{work / 'results/tiny/mlflow.db'}")
    runs = mlflow.search_runs(experiment_names=["clothreg-tiny"])
    assert set(runs["tags.clothreg.stage"]) == {"ingest", "normalize"}
    assert set(runs["tags.clothreg.config"]) == {"tiny"}
    assert set(runs["tags.clothreg.garment"]) == {"grid"}
    assert runs["tags.clothreg.git_commit"].str.len().min() >= 7


@pytest.mark.parametrize("change,words", [
    (lambda c: c["registration"]["variants"].update(ours={"tau": 999}), "tau=999"),
    (lambda c: c["splits"].update(offset=c["splits"]["stride"]), "splits/offset"),
    (lambda c: c["registration"]["defaults"].update(rho=0), "rho"),
])
def test_dry_run_refuses_bad_values(tmp_path, change, words):
    """Values a job would fail on, hours into a run, stop `snakemake -n` at once."""
    config = yaml.safe_load((REPO / "config" / "smoke.yaml").read_text())
    change(config)
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(config))
    result = snakemake("-n", "--configfile", str(tmp_path / "bad.yaml"))
    assert result.returncode != 0
    assert words in result.stdout + result.stderr


def test_rerun_replaces_the_tools_folder_and_quotes_the_tracking_uri(ingest_run):
    """Snakemake deletes a job's declared outputs before rerunning it; the folder keeps the
    marker of atomic_dir, so the rerun replaces it. The tracking URI reaches the shell
    quoted: a path with a space, a quote and a `$` is taken literally."""
    from clothreg.atomic import OUTPUT_MARKER

    work, _ = ingest_run
    odd = work / "odd dir 'q' $HOME"
    config = yaml.safe_load((work / "tiny.yaml").read_text())
    config["mlflow"] = {"tracking_uri": f"sqlite:///{odd / 'mlflow.db'}"}
    (work / "odd.yaml").write_text(yaml.safe_dump(config))
    result = snakemake("--cores", "1", "--configfile", str(work / "odd.yaml"), "-d", str(work),
                       "results/tiny/data/grid/meta.json", "--forcerun", "ingest")
    assert result.returncode == 0, result.stdout + result.stderr
    assert (work / "results/tiny/data/grid" / OUTPUT_MARKER).is_file()
    assert (odd / "mlflow.db").is_file()


def _planned_jobs(work: Path) -> str:
    result = snakemake("-n", "--configfile", str(work / "copy.yaml"), "-d", str(work),
                       "results/copy/data/grid/meta.json")
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout


def test_a_capture_copied_again_does_not_rerun_but_an_edited_one_does(tmp_path):
    """A capture folder copied again (same bytes, new modification times) leaves the
    results as they are; an edited frame or template reruns ingest. The template is padded
    past Snakemake's default 1 MB checksum limit, as a real 10k-vertex template is."""
    from conftest import write_ingest_inputs

    write_ingest_inputs(tmp_path)
    template = tmp_path / "template.obj"
    with template.open("a") as obj:
        obj.write(("# " + "x" * 98 + "\n") * 12_000)  # 1.2 MB of comment lines
    config = {"run": "copy", "garments": {"grid": {
        "source": "ingest", "frames": str(tmp_path / "frames"), "template": str(template)}}}
    (tmp_path / "copy.yaml").write_text(yaml.safe_dump(config))
    result = snakemake("--cores", "1", "--configfile", str(tmp_path / "copy.yaml"),
                       "-d", str(tmp_path), "results/copy/data/grid/meta.json",
                       env={"MLFLOW_TRACKING_URI": ""})
    assert result.returncode == 0, result.stdout + result.stderr

    later = template.stat().st_mtime + 3600
    inputs = [template, tmp_path / "frames", *(tmp_path / "frames").iterdir()]
    for path in inputs:
        os.utime(path, (later, later))
    assert "Nothing to be done" in _planned_jobs(tmp_path)

    frame = tmp_path / "frames" / "f001.ply"
    edited = trimesh.load(frame, process=False)
    edited.vertices[0] += 5.0
    edited.export(frame)
    os.utime(frame, (later + 60, later + 60))
    assert "ingest" in _planned_jobs(tmp_path)


def test_a_missing_frames_folder_stops_the_dry_run_in_one_line(tmp_path):
    from conftest import write_ingest_inputs

    write_ingest_inputs(tmp_path)
    config = {"run": "gone", "garments": {"grid": {
        "source": "ingest", "frames": str(tmp_path / "absent"),
        "template": str(tmp_path / "template.obj")}}}
    (tmp_path / "gone.yaml").write_text(yaml.safe_dump(config))
    result = snakemake("-n", "-q", "--configfile", str(tmp_path / "gone.yaml"), "-d", str(tmp_path))
    out = result.stdout + result.stderr
    assert result.returncode != 0
    lines = [line for line in out.splitlines() if "absent" in line]
    assert lines and "garments/grid/frames" in lines[0] and "does not exist" in lines[0]
    assert "Traceback" not in out


@pytest.mark.parametrize("key", ["user_scans", "table"])
def test_a_missing_scans_folder_or_frames_table_stops_the_dry_run(tmp_path, key):
    """A user's scans or an ingest table that is not there stops `snakemake -n` naming the
    config key, not as a missing input file later."""
    from conftest import write_ingest_inputs

    write_ingest_inputs(tmp_path)
    garment = {"source": "ingest", "frames": str(tmp_path / "frames"),
               "template": str(tmp_path / "template.obj")}
    config = {"run": "gone", "garments": {"grid": garment}}
    if key == "table":
        garment["table"] = str(tmp_path / "absent.csv")
    else:
        config["user_scans"] = {"grid": str(tmp_path / "absent")}
    (tmp_path / "gone.yaml").write_text(yaml.safe_dump(config))
    result = snakemake("-n", "-q", "--configfile", str(tmp_path / "gone.yaml"), "-d", str(tmp_path))
    out = result.stdout + result.stderr
    assert result.returncode != 0
    named = "user_scans/grid" if key == "user_scans" else "garments/grid/table"
    lines = [line for line in out.splitlines() if "absent" in line]
    assert lines and named in lines[0] and "no such" in lines[0], out
    assert "Traceback" not in out and "MissingInput" not in out


def forced_commands(first: str, second: str, *markers: str) -> list[list[str]]:
    """The smoke run's shell commands of the rules ``first`` and ``second`` (``-n -p``,
    forced), those of each marker: what settings each rule's jobs are given."""
    result = snakemake("-n", "-p", "--nolock", "--forcerun", first, second,
                       "--configfile", "config/smoke.yaml")
    out = result.stdout + result.stderr
    assert result.returncode == 0, out
    lines = [[line for line in out.splitlines() if marker in line] for marker in markers]
    assert all(lines), out
    return lines


def test_no_job_reads_threads_in_its_settings():
    """`threads` reaches a job as --threads (its rule's {threads}), never in its settings:
    more threads rerun nothing, as --cores lowering them does not."""
    result = snakemake("-n", "-p", "--nolock", "--forceall", "--configfile", "config/smoke.yaml")
    out = result.stdout + result.stderr
    assert result.returncode == 0, out
    lines = out.splitlines()
    given = [line for line in lines if "--settings" in line]
    threaded = [line for line in lines if "--threads " in line]
    assert given and threaded, out
    assert not [line for line in given if '"threads"' in line]
    assert any("bake-uv" in line and '"resolution"' in line for line in threaded)


def test_synorim_training_does_not_read_its_test_time_settings():
    """train_synorim's settings leave out SyNoRiM's test-time keys (a change of
    test_passes reruns inference only), which infer_coarse's keep."""
    train, infer = forced_commands("train_synorim", "infer_coarse", "clothreg train-synorim",
                                   "infer-coarse --method synorim")
    assert all('"test_passes"' not in line and '"descriptor_steps"' in line for line in train)
    assert all('"test_passes"' in line for line in infer)


def test_scans_do_not_read_the_noise_levels():
    """The rendering leaves out scans.noise and a noisy set the other levels (its own is
    its wildcard): a level added reruns that set and what reads it, not every garment's
    scans and the whole chain after them."""
    render, noise = forced_commands("scans", "scan_noise", "clothreg scans ",
                                    "clothreg noise ")
    assert all('"noise"' not in line and '"rig"' in line for line in render)
    assert all('"gaussian"' not in line and '"reestimate_normals": true' in line
               for line in noise)


def test_prior_training_does_not_read_the_quality_sample_count():
    """train_prior's settings leave out prior.quality_samples, which prior_quality reads
    (its -n): more quality samples rerun that report, not the prior and all after it."""
    train, quality = forced_commands("train_prior", "prior_quality", "clothreg train-prior ",
                                     "clothreg prior-quality ")
    assert all('"quality_samples"' not in line and '"steps": 40' in line for line in train)
    assert all(" -n 4 " in line for line in quality)


def test_a_baseline_reads_its_own_settings_only():
    """Each baseline's training and runs get its own block of `baselines` (and where it
    runs): a change of the VAE's steps reruns neither PCA nor the refinements."""
    pca, refined = forced_commands("train_baseline", "run_baseline",
                                   "clothreg train-baseline --method pca",
                                   "run-baseline --method lap_reg")
    assert all('"pca": {"variance": 0.95}' in line and '"vae"' not in line
               and '"refine"' not in line for line in pca)
    assert all('"refine"' in line and '"vae"' not in line and '"coded"' not in line
               for line in refined)


def test_the_simple_coarse_methods_read_their_own_settings_only():
    """The mean shape reads none of the synorim block and ICP its two keys: a change of
    SyNoRiM's settings reruns neither their targets nor the registrations from them."""
    from clothreg.coarse.settings import INFER_KEYS, SIMPLE_METHOD_KEYS
    from clothreg.methods import COARSE_METHODS

    assert set(SIMPLE_METHOD_KEYS) < set(COARSE_METHODS)
    assert all(set(keys) <= set(INFER_KEYS) for keys in SIMPLE_METHOD_KEYS.values())
    mean, icp, synorim = forced_commands("infer_coarse", "train_synorim",
                                         "infer-coarse --method mean",
                                         "infer-coarse --method icp",
                                         "infer-coarse --method synorim")
    assert all("--settings '{}'" in line for line in mean)
    assert all("""--settings '{"icp_iterations": 30, "icp_trim": 0.9}'""" in line
               for line in icp)
    assert all('"test_passes"' in line and '"icp_trim"' in line for line in synorim)


def test_a_study_reads_its_own_rows_variants_only():
    """A study's table reads the registration defaults and the variants among its rows: a
    change of the stitching variant reruns the seams study, not the tau one."""
    table3, seams = forced_commands("study_table", "all", "clothreg study --study table3",
                                    "clothreg study --study seams")
    assert all('"ours_tau0"' in line and '"ours_nostitch"' not in line
               and '"defaults"' in line for line in table3)
    assert all('"ours_nostitch"' in line and '"ours_tau0"' not in line for line in seams)
