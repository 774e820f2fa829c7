"""The conda env files of the rule groups are true for their rules.

Each pins what requirements/constraints.txt (or the Makefile) pins, and provides every
third-party package that the ``python -m clothreg <command>`` of each rule using it can
import. Conda cannot run here, so the imports are read statically (import_walk.py): from
the command's function through every clothreg function, class and module it reaches.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from import_walk import (
    PACKAGE,
    TOP,
    Unit,
    distribution_key,
    import_chain,
    missing_from,
    reachable_imports,
    third_party,
)

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src"
RULES = REPO / "workflow" / "rules"
ENVS = REPO / "envs"
# Packages no command may import while the parser is built (`clothreg --help` stays fast
# and works in every env).
HEAVY = ("torch", "diffusers", "open3d", "mujoco", "pyrender", "OpenGL", "mlflow",
         "sklearn", "pandas", "matplotlib", "trimesh", "scipy")


def pins(lines) -> dict[str, str]:
    found = {}
    for line in lines:
        match = re.match(r"^\s*([A-Za-z0-9_.-]+)==([^\s;]+)", line)
        if match:
            found[distribution_key(match.group(1))] = match.group(2)
    return found


def pip_install_pins(script: Path) -> dict[str, str]:
    """The ``name==version`` words of a script's ``pip install`` lines."""
    return pins(word for line in script.read_text().splitlines() if "pip install" in line
                for word in line.split() if "==" in word)


CONSTRAINTS = pins((REPO / "requirements" / "constraints.txt").read_text().splitlines())
MAKEFILE_PINS = pip_install_pins(REPO / "Makefile")


# --- what an env file provides --------------------------------------------------------

def env_packages(env: Path) -> set[str]:
    """Distributions an env file installs: conda and pip dependencies, and the
    ``pip install`` lines of its Snakemake post-deploy script (``<env>.post-deploy.sh``)."""
    spec = yaml.safe_load(env.read_text())
    names = set()
    for dep in spec["dependencies"]:
        lines = dep["pip"] if isinstance(dep, dict) else [dep.split("::")[-1]]
        names |= {distribution_key(re.split(r"[\s=<>!~\[;]", line)[0]) for line in lines}
    return names | set(post_deploy_pins(env))


def post_deploy_pins(env: Path) -> dict[str, str]:
    """What the env's post-deploy script (run by Snakemake in the new env) installs."""
    script = env.with_name(env.name.removesuffix(".yaml") + ".post-deploy.sh")
    return pip_install_pins(script) if script.is_file() else {}


def env_pins(env: Path) -> dict[str, str]:
    spec = yaml.safe_load(env.read_text())
    pip = next(d["pip"] for d in spec["dependencies"] if isinstance(d, dict) and "pip" in d)
    return pins(pip) | post_deploy_pins(env)


# --- the rules and their commands ------------------------------------------------------

@dataclass(frozen=True)
class Rule:
    name: str
    smk: str
    env: Path | None
    command: str | None


def workflow_rules(folder: Path = RULES) -> list[Rule]:
    """Each rule's (or checkpoint's) conda env and the clothreg command its shell runs."""
    rules = []
    for smk in sorted(folder.glob("*.smk")):
        blocks = re.split(r"^(?:rule|checkpoint)\s+(\w+)\s*:", smk.read_text(), flags=re.M)
        for name, body in zip(blocks[1::2], blocks[2::2], strict=True):
            env = re.search(r'^\s+conda:\s*\n\s*"([^"]+)"', body, re.M)
            command = re.search(r'^\s+shell:\s*\n\s*"python -m clothreg ([\w-]+)', body, re.M)
            rules.append(Rule(name, smk.name,
                              (smk.parent / env.group(1)).resolve() if env else None,
                              command.group(1) if command else None))
    return rules


def parser_entries() -> list[Unit]:
    """What building the parser runs: ``__main__`` and the top level and ``register`` of
    every command module."""
    from clothreg import cli

    modules = [f"{PACKAGE}.__main__", *cli.COMMAND_MODULES]
    return [(m, TOP) for m in modules] + [(m, "register") for m in cli.COMMAND_MODULES]


def command_entries(command: str) -> list[Unit]:
    """What ``python -m clothreg <command>`` runs: the parser, and the function the
    subcommand dispatches to."""
    from clothreg import cli

    sub = next(a for a in cli.build_parser()._actions
               if isinstance(a, argparse._SubParsersAction))
    func = sub.choices[command].get_default("func")
    return [*parser_entries(), (func.__module__, TOP), (func.__module__, func.__name__)]


def env_problems(env: Path, entries: list[Unit], src: Path = SRC) -> list[str]:
    """One line per third-party package the walk from ``entries`` imports that ``env``
    does not install, with the chain of imports that reaches it."""
    modules = reachable_imports(entries, src)
    return [import_chain(modules, min(m for m in modules if m.split(".")[0] == top))
            for top in missing_from(env_packages(env), modules)]


RULE_COMMANDS = [r for r in workflow_rules() if r.command]


# --- tests -----------------------------------------------------------------------------

@pytest.mark.parametrize("env", sorted(p.name for p in ENVS.glob("*.yaml")))
def test_env_pins_match_constraints(env):
    """What the Makefile installs itself (torch, pyrender --no-deps) is pinned there."""
    pinned = env_pins(ENVS / env)
    allowed = CONSTRAINTS | MAKEFILE_PINS
    assert pinned
    assert {name: v for name, v in pinned.items() if allowed.get(name) != v} == {}, env


def test_every_rule_uses_an_existing_env():
    assert [f"{r.smk}: {r.name}" for r in workflow_rules() if r.env and not r.env.is_file()] == []


def test_every_rule_that_runs_clothreg_has_an_env():
    assert len(RULE_COMMANDS) > 20  # the regex still finds the rules
    assert [f"{r.smk}: {r.name}" for r in RULE_COMMANDS if r.env is None] == []


@pytest.mark.parametrize("rule", RULE_COMMANDS, ids=lambda r: r.name)
def test_the_env_of_a_rule_provides_what_its_command_imports(rule):
    problems = env_problems(rule.env, command_entries(rule.command))
    assert problems == [], (f"{rule.smk}: rule {rule.name} (clothreg {rule.command}) "
                            f"imports what {rule.env.name} does not install: {problems}")


def test_building_the_parser_needs_only_what_every_env_installs():
    for env in sorted(ENVS.glob("*.yaml")):
        assert env_problems(env, parser_entries()) == [], env.name


def test_building_the_parser_imports_no_heavy_package():
    code = ("import sys; from clothreg.cli import build_parser; build_parser(); "
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={"PYTHONPATH": str(SRC)})
    assert out.stdout.strip() == "[]"


def write_package(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


SYNTHETIC = {
    f"{PACKAGE}/__init__.py": "",
    f"{PACKAGE}/entry.py": ("import json\n\ndef run():\n    helper()\n\n"
                            "def helper():\n    from .lazy import Model\n    Model().fit()\n\n"
                            "def unused():\n    import unreached_dist\n"),
    # a package that loads its names on first use, as clothreg.prior does
    f"{PACKAGE}/lazy/__init__.py": "def __getattr__(name):\n    ...\n",
    f"{PACKAGE}/lazy/model.py": ("import yaml\n\nclass Base:\n"
                                "    def fit(self):\n        import sklearn\n\n"
                                "    def export(self):\n        import never_named_dist\n\n"
                                "class Model(Base):\n    pass\n"),
}
ENV = ("channels: [conda-forge]\ndependencies:\n  - python=3.11\n  - pip\n  - pip:\n"
       "      - PyYAML==6.0.4\n")


def test_the_walk_follows_calls_methods_lazy_packages_and_imports_in_functions(tmp_path):
    src = write_package(tmp_path, SYNTHETIC)
    modules = reachable_imports([(f"{PACKAGE}.entry", "run")], src)
    assert third_party(modules) == {"yaml", "sklearn"}
    assert missing_from({"pyyaml", "scikit-learn"}, modules) == []


def test_an_import_the_env_lacks_fails(tmp_path):
    src = write_package(tmp_path / "src", SYNTHETIC)
    env = write_package(tmp_path, {"envs/light.yaml": ENV}) / "envs" / "light.yaml"
    assert env_problems(env, [(f"{PACKAGE}.entry", "run")], src) == [
        "sklearn <- clothreg.lazy.model:Base.fit <- clothreg.lazy.model:Base"
        " <- clothreg.lazy.model:Model <- clothreg.entry:helper <- clothreg.entry:run"]
    env.write_text(ENV + "      - scikit-learn==1.9.1\n")
    assert env_problems(env, [(f"{PACKAGE}.entry", "run")], src) == []


def test_env_files_name_distributions_not_import_names(tmp_path):
    env = tmp_path / "light.yaml"
    env.write_text(ENV + "      - numpy==2.4.6\n")
    (tmp_path / "light.post-deploy.sh").write_text("pip install --no-deps opencv-python==4\n")
    assert env_packages(env) == {"python", "pip", "numpy", "pyyaml", "opencv-python"}
    assert missing_from(env_packages(env), {"numpy.linalg", "yaml", "cv2", "os"}) == []
    assert missing_from(env_packages(env), {"yaml", "torch.nn"}) == ["torch"]


def test_rules_are_read_from_the_smk_files(tmp_path):
    (tmp_path / "x.smk").write_text(
        'rule a:\n    conda:\n        "../envs/core.yaml"\n    shell:\n'
        '        "python -m clothreg bake-uv --out {output} "\n        "> {log}"\n\n'
        'checkpoint b:\n    shell:\n        "python -m clothreg list-scans"\n\n'
        'rule c:\n    input:\n        "x"\n')
    assert [(r.name, r.env and r.env.name, r.command) for r in workflow_rules(tmp_path)] == [
        ("a", "core.yaml", "bake-uv"), ("b", None, "list-scans"), ("c", None, None)]
