"""The SLURM test cluster's guard of the system config (tests/slurm/cluster.sh ``link``).

The cluster links /etc/slurm/slurm.conf to its own config while it runs. A killed test run
leaves that link behind; the next run must take it over (else every later SLURM test
skips), while a link to a cluster that still runs, or a real config, is never touched.
The system config's path is redirected into ``tmp_path`` here.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

CLUSTER = Path(__file__).resolve().parent / "slurm" / "cluster.sh"
SKIPPED = 77

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _link(state: Path, system_conf: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "CLUSTER_SYSTEM_CONF": str(system_conf)}
    return subprocess.run(["bash", str(CLUSTER), "link", str(state)], env=env,
                          capture_output=True, text=True, timeout=30)


@pytest.fixture
def system_conf(tmp_path: Path) -> Path:
    """Where the system config would be, its folder made."""
    (tmp_path / "system").mkdir()
    return tmp_path / "system" / "slurm.conf"


def _other_cluster(tmp_path: Path, slurmctld_pid: int | None) -> Path:
    state = tmp_path / "other"
    (state / "etc").mkdir(parents=True)
    (state / "etc" / "slurm.conf").write_text("ClusterName=other\n")
    if slurmctld_pid is not None:
        (state / "slurmctld.pid").write_text(f"{slurmctld_pid}\n")
    return state / "etc" / "slurm.conf"


def test_a_stale_link_of_a_killed_test_cluster_is_taken_over(tmp_path, system_conf):
    system_conf.symlink_to(_other_cluster(tmp_path, slurmctld_pid=None))
    run = _link(tmp_path / "ours", system_conf)
    assert run.returncode == 0, run.stderr
    assert os.readlink(system_conf) == str(tmp_path / "ours" / "etc" / "slurm.conf")


def test_a_link_of_a_running_test_cluster_is_left_alone(tmp_path, system_conf):
    other = _other_cluster(tmp_path, slurmctld_pid=os.getpid())  # a live process
    system_conf.symlink_to(other)
    run = _link(tmp_path / "ours", system_conf)
    assert run.returncode == SKIPPED
    assert "another running test cluster" in run.stderr
    assert os.readlink(system_conf) == str(other)


def test_a_real_slurm_config_is_never_touched(tmp_path, system_conf):
    system_conf.write_text("ClusterName=production\n")
    run = _link(tmp_path / "ours", system_conf)
    assert run.returncode == SKIPPED
    assert system_conf.read_text() == "ClusterName=production\n"
