"""Test hook: with CLOTHREG_TEST_WRITE_LOG set, every Python process of a workflow run
(Snakemake's jobs put this folder on PYTHONPATH) appends the renames and folder creations
it makes to that file, in order: how tests/test_slurm.py sees the order of a job's writes
(an output of clothreg.atomic appears by a rename). Nothing here changes what is written."""

import os
import sys

_LOG = os.environ.get("CLOTHREG_TEST_WRITE_LOG")
_EVENTS = {"os.rename": ("rename", 1), "os.mkdir": ("mkdir", 0)}


def _log_write(event: str, args: tuple) -> None:
    if event in _EVENTS:
        kind, index = _EVENTS[event]
        path = os.path.abspath(os.fsdecode(args[index]))
        # One short line per write, appended: lines of concurrent jobs never interleave.
        with open(_LOG, "a") as log:
            log.write(f"{kind}\t{path}\n")


if _LOG:
    sys.addaudithook(_log_write)
