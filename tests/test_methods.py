"""clothreg.methods: one registry of method names, read by the package and the workflow.

The workflow's input functions (workflow/rules/common.smk, plain Python) run here on every
shipped config: each name they can produce resolves in the package, and the files they
give a job (trained model, coarse targets) are the ones the package's stage asks for.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from conftest import grid_template

from clothreg import methods
from clothreg.config import load_config
from clothreg.errors import ConfigError, InputError
from clothreg.methods import ENTRIES, TABLES, registered, resolve, table_rows

REPO = Path(__file__).resolve().parents[1]
CONFIGS = sorted(REPO.glob("config/*.yaml"))
GARMENT = "g"


def workflow_functions(config_path: Path) -> dict:
    """common.smk's globals for a config, as Snakemake sets them up (the checkpoint of the
    registration shards replaced: it needs the split files)."""
    from snakemake.exceptions import WorkflowError
    from snakemake.io import expand

    common = REPO / "workflow" / "rules" / "common.smk"
    namespace = {"config": load_config(config_path), "expand": expand, "checkpoints": None,
                 "workflow": SimpleNamespace(basedir=str(REPO)), "WorkflowError": WorkflowError,
                 "shell": SimpleNamespace(prefix=lambda text: None)}
    exec(compile(common.read_text(), str(common), "exec"), namespace)
    namespace["registration_shards"] = lambda method, garment: [f"shards of {method}"]
    return namespace


def workflow_names(wf: dict) -> list[str]:
    """Every method name the rules of a config can ask for."""
    config = wf["config"]
    return list(dict.fromkeys([*wf["EVALUATED"], *wf["table_methods"]("table2"),
                               *wf["table_methods"]("table4"), *wf["VARIANTS"],
                               config["evaluation"]["floor_method"], *wf["COARSE_METHODS"]]))


def wildcards(method: str, scanset: str = "test") -> SimpleNamespace:
    return SimpleNamespace(method=method, garment=GARMENT, scanset=scanset)


@pytest.fixture(scope="module", params=CONFIGS, ids=lambda path: path.stem)
def wf(request):
    return workflow_functions(request.param)


def test_every_workflow_name_resolves_with_its_rule(wf):
    variants = wf["VARIANT_SETTINGS"]
    rule_of = {"coarse": "|".join(methods.COARSE_METHODS),
               "baseline": methods.name_pattern("baseline"),
               "ours": "|".join(wf["VARIANTS"])}
    for name in workflow_names(wf):
        method = resolve(name, variants)
        assert method.name == name
        assert re.fullmatch(rule_of[method.kind], name), (name, method.kind)
    assert resolve(wf["config"]["evaluation"]["floor_method"], variants).kind == "ours"


def test_workflow_inputs_are_the_registry_s(wf):
    results = wf["RESULTS"]
    for name in workflow_names(wf):
        method = resolve(name, wf["VARIANT_SETTINGS"])
        folder = {"coarse": "coarse", "baseline": "baselines"}.get(method.kind)
        expected = ([f"{results}/{folder}/{name}/{GARMENT}/test.npz"] if folder
                    else [f"shards of {name}"])
        assert wf["results_of"](name, GARMENT) == expected
        inputs = {"coarse": wf["coarse_model"], "baseline": wf["baseline_run_inputs"],
                  "ours": wf["variant_inputs"]}[method.kind](wildcards(name))
        model = f"{results}/models/{GARMENT}/{method.model}/model.safetensors"
        coarse = f"{results}/coarse/{method.coarse}/{GARMENT}/test.npz"
        assert inputs.get("model") == (model if method.model and method.kind != "ours" else None)
        assert inputs.get("coarse") == (coarse if method.needs_coarse else None)


def test_a_method_on_noisy_scans_reads_them_everywhere(wf):
    """``<name>@<noise>``: its registration scans, coarse targets and result files are
    those of the noisy scan set; its model and settings those of ``<name>``."""
    results = wf["RESULTS"]
    for name in workflow_names(wf):
        noisy = f"{name}@gaussian_2.5"
        method = resolve(noisy, wf["VARIANT_SETTINGS"])
        assert (method.name, method.bare, method.scans) == (noisy, name, "test_gaussian_2.5")
        assert replace(method, name=name, scans="test") == resolve(name, wf["VARIANT_SETTINGS"])
        coarse = f"{results}/coarse/{method.coarse}/{GARMENT}/test_gaussian_2.5.npz"
        if method.kind == "ours":
            assert wf["results_of"](noisy, GARMENT) == [f"shards of {noisy}"]
            assert wf["method_scans"](wildcards(noisy)) == \
                f"{results}/scans/{GARMENT}/test_gaussian_2.5.npz"
            assert wf["variant_inputs"](wildcards(noisy)).get("coarse") == \
                (coarse if method.needs_coarse else None)
            assert wf["variant_settings"](noisy) == wf["variant_settings"](name)
            assert re.fullmatch(f"({'|'.join(wf['VARIANTS'])}){wf['ON_NOISY_SCANS']}", noisy)
        else:
            folder = "coarse" if method.kind == "coarse" else "baselines"
            assert wf["results_of"](noisy, GARMENT) == \
                [f"{results}/{folder}/{name}/{GARMENT}/test_gaussian_2.5.npz"]
            assert re.fullmatch(wf["TEST_SCAN_SETS"], method.scans)
        if method.kind == "baseline":
            inputs = wf["baseline_run_inputs"](wildcards(name, "test_gaussian_2.5"))
            assert inputs.get("coarse") == (coarse if method.needs_coarse else None)


@pytest.mark.parametrize("name,words", [
    ("ours@gauss_2", "'gauss_2' is not a noisy scan set"),
    ("ours@gaussian_", "'gaussian_' is not a noisy scan set"),
    ("nope@laplace_3", "unknown method 'nope'"),
])
def test_bad_noisy_names_are_config_errors(name, words):
    with pytest.raises(ConfigError, match=words):
        resolve(name, {"ours": {}})


def test_study_rows_of_every_config(wf):
    """Each study's rows resolve (registration variants where the study varies one), and
    the noise study puts each of its methods on the clean and every noisy scan set."""
    experiments = wf["EXPERIMENTS"]
    noisy = wf["SCAN_NOISE_VARIANTS"]
    assert wf["study_methods"]("noise") == [
        m if n is None else f"{m}@{n}" for m in experiments["noise"] for n in [None, *noisy]]
    for study in ("table3", "seams"):
        rows = wf["study_methods"](study)
        assert all(resolve(r, wf["VARIANT_SETTINGS"]).kind == "ours" for r in rows)
        assert set(wf["STUDY_GARMENTS"]) <= set(wf["GARMENTS"])


def _stage_demand(name: str, template, **files) -> str:
    """The file a baseline's stage refuses to run without, given these ('' if none)."""
    from clothreg.baselines.settings import BaselinesSettings
    from clothreg.baselines.solve import run_method

    try:
        run_method(name, np.zeros(0, int), None, None, template.vertices, template.faces,
                   BaselinesSettings(), **files)
    except ConfigError as exc:
        return str(exc)
    return ""


def test_each_stage_asks_for_what_the_workflow_gives(wf):
    """The files the workflow's input functions hand a job are those its stage needs."""
    from clothreg.coarse.stage import make_method
    from clothreg.registration.settings import RegistrationSettings

    template = grid_template(15)  # 225 vertices: room for 200 keypoints
    none = np.zeros((0, template.n_vertices, 3))
    for name in workflow_names(wf):
        method = resolve(name, wf["VARIANT_SETTINGS"])
        if method.kind == "coarse":
            given = wf["coarse_model"](wildcards(name))
            if "model" in given:
                with pytest.raises(InputError, match="--model is required"):
                    make_method(name, template.vertices, None, None, {}, 0)
            else:
                assert callable(make_method(name, template.vertices, None, None, {}, 0))
        elif method.kind == "ours":
            settings = RegistrationSettings.from_dict(wf["VARIANT_SETTINGS"][name])
            assert ("coarse" in wf["variant_inputs"](wildcards(name))) == (settings.keypoints == 0)
        else:
            given = wf["baseline_run_inputs"](wildcards(name))
            without_coarse = _stage_demand(name, template, truth=none)
            assert ("(--coarse) are needed" in without_coarse) == ("coarse" in given), name
            without_model = _stage_demand(name, template, coarse=none, truth=none)
            model = Path(given["model"]).parent.name if "model" in given else None
            assert without_model == (f"baseline {name}: --model (models/<garment>/{model}) is "
                                     "needed" if model else ""), name


def test_the_implementations_cover_the_registry():
    from clothreg.baselines.refine import REFINEMENTS
    from clothreg.cli import build_parser

    assert methods.REFINED == REFINEMENTS
    commands = build_parser()._subparsers._group_actions[0].choices
    choices = {command: next(a.choices for a in commands[command]._actions if a.dest == "method")
               for command in ("infer-coarse", "train-baseline")}
    assert tuple(choices["infer-coarse"]) == methods.COARSE_METHODS
    assert tuple(choices["train-baseline"]) == methods.BASELINE_MODELS
    models = {entry.model for entry in ENTRIES if entry.kind == "baseline"} - {None}
    assert models == set(methods.BASELINE_MODELS)


def test_the_paper_tables_resolve():
    """Every row of Table 2 and Table 4 is a registered name or a variant of the paper
    config; a row named on one side only fails here."""
    variants = workflow_functions(REPO / "config" / "paper.yaml")["VARIANT_SETTINGS"]
    for table, rows in TABLES.items():
        assert table_rows(table, variants) == list(rows)
        assert [resolve(row, variants).kind for row in rows if not registered(row)] == \
            ["ours"] * sum(not registered(row) for row in rows)
    assert table_rows("table4") == [row for row in TABLES["table4"] if not row.startswith("ours")]


def test_names_resolve_to_their_model_coarse_and_keypoints():
    assert resolve("vae_kp100") == resolve("vae_kp100", kind="baseline")
    vae = resolve("vae_kp100")
    assert (vae.kind, vae.base, vae.model, vae.coarse, vae.keypoints) == \
        ("baseline", "vae", "vae", None, 100)
    assert (resolve("arap").model, resolve("arap").coarse) == (None, "synorim")
    assert (resolve("3dcoded_opt").model, resolve("3dcoded_opt").needs_coarse) == \
        ("3dcoded", False)
    assert resolve("synorim").model == "synorim" and resolve("icp").model is None
    sparse = resolve("ours_kp50", {"ours_kp50": {"keypoints": 50, "coarse": "icp"}})
    assert (sparse.kind, sparse.model, sparse.coarse, sparse.keypoints) == \
        ("ours", "prior", None, 50)
    assert resolve("ours", {"ours": {"coarse": "icp"}}).coarse == "icp"
    with pytest.raises(AttributeError):
        sparse.keypoints = 3  # frozen


@pytest.mark.parametrize("name,variants,kind,words", [
    ("nope", None, None, "unknown method 'nope'; known: synorim, mean, icp, lap_reg"),
    ("pca_kp0", None, None, "unknown method 'pca_kp0'"),
    ("ours", None, None, "unknown method 'ours'"),
    ("ours_tau9", {"ours": {}}, None, "unknown method 'ours_tau9'; known: .*vae_kp<N>, ours"),
    ("pca", None, "coarse", "unknown coarse method 'pca'; known: synorim, mean, icp$"),
    ("pca", {"pca": {}}, None, "variants/pca: a variant cannot take the name of a baseline"),
    ("ours", {"ours": {"coarse": "nope"}}, None, "variants/ours: coarse 'nope' is not a coarse"),
])
def test_unknown_names_are_config_errors(name, variants, kind, words):
    with pytest.raises(ConfigError, match=words):
        resolve(name, variants, kind=kind)


def test_every_registered_name_has_a_rule_and_unknown_ones_stop_the_run(tmp_path):
    """One instance of every registry entry is a target the workflow can build (a name
    registered but given no rule fails here); an unknown name stops the dry run."""
    run = yaml.safe_load((REPO / "config" / "smoke.yaml").read_text())
    names = [entry.pattern.replace(methods.KEYPOINT_SUFFIX, "_kp7") for entry in ENTRIES]
    targets = [f"results/{run['run']}/metrics/{name}/tshirt1.parquet" for name in names]
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}

    def dry_run(config: Path, *targets: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"),
                               *targets, "-n", "-q", "--nolock", "--configfile", str(config)],
                              cwd=REPO, env=env, capture_output=True, text=True, timeout=600)

    done = dry_run(REPO / "config" / "smoke.yaml", *targets)
    assert done.returncode == 0, done.stdout + done.stderr
    run["evaluation"]["methods"].append("pca_kp")
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(run))
    bad = dry_run(tmp_path / "bad.yaml")
    assert bad.returncode != 0
    assert "invalid config: evaluation/methods: unknown method 'pca_kp'" in bad.stdout + bad.stderr


def test_every_baseline_reads_a_block_of_the_baselines_settings():
    """BASELINE_BLOCKS names, for each baseline of the registry, a sub-block that the
    baselines settings have: the workflow passes a baseline's jobs that one alone."""
    from dataclasses import fields

    from clothreg.baselines.settings import BaselinesSettings
    bases = {entry.base for entry in ENTRIES if entry.kind == "baseline"}
    assert set(methods.BASELINE_BLOCKS) == bases and set(methods.BASELINE_MODELS) <= bases
    assert set(methods.BASELINE_BLOCKS.values()) <= {f.name for f in fields(BaselinesSettings)}
