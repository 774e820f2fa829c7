"""Atomic outputs: write under a temporary name in the same folder, then rename.

A killed job therefore never leaves a half-written file (or folder) that looks
complete to Snakemake or to a later stage. A stage with several outputs writes those the
later stages read last: past a checkpoint Snakemake reruns a killed job only when one of
them is missing (docs/slurm.md). A SIGKILL skips the cleanup and leaves the temporary,
named ``.<name>.<pid>-<host>.<random>.tmp...``: the next write of the same output on that
host removes it once its writer is gone, and nothing else.

Output folders carry a marker file (:data:`OUTPUT_MARKER`) that records the command that
made the folder and, for one written whole, the files it wrote there. A rerun of that
command replaces the folder while it holds nothing else; a folder another command made,
or one holding anything the tool did not write (or a folder of the user's that holds
anything), is never deleted unless ``overwrite`` is asked for, and an output is never an
input or a folder around one.
"""

from __future__ import annotations

import contextlib
import contextvars
import json
import os
import re
import shutil
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clothreg.errors import InputError

if TYPE_CHECKING:  # imported where used: the CLI imports this module at every start
    import numpy as np
    import pandas as pd

OUTPUT_MARKER = ".clothreg-output"
MARKER_NOTE = ("Made by clothreg: a rerun of the command replaces this folder while it holds "
               "only the files listed here (none listed: it fills the folder file by file).")
# The command whose outputs are being written (the CLI sets it): what a marker records.
COMMAND: contextvars.ContextVar[str | None] = contextvars.ContextVar("clothreg_command",
                                                                    default=None)


@contextlib.contextmanager
def made_by(command: str) -> Iterator[None]:
    """The folders marked within are recorded as made by ``command``."""
    token = COMMAND.set(command)
    try:
        yield
    finally:
        COMMAND.reset(token)


def write_marker(folder: Path, files: list[str] | None) -> None:
    """Mark ``folder`` as made by the current command; ``files``: what it wrote there
    (None for a folder filled file by file, whose files are not recorded)."""
    record = {"note": MARKER_NOTE, "command": COMMAND.get(), "files": files}
    (folder / OUTPUT_MARKER).write_text(json.dumps(record, indent=1) + "\n")


def read_marker(folder: Path) -> dict[str, Any] | None:
    """A folder's marker record; None when it has no marker. An older clothreg's marker
    (plain text) or one the user made (``touch``, README) records nothing: ``{}``."""
    try:
        record = json.loads((folder / OUTPUT_MARKER).read_text())
    except FileNotFoundError:
        return None
    except (ValueError, UnicodeDecodeError):
        return {}
    if not isinstance(record, dict) or "command" not in record:
        return {}
    files = record.get("files")
    listed = files is None or (isinstance(files, list) and all(isinstance(f, str) for f in files))
    return {"command": record["command"], "files": files} if listed else {}


# Snakemake's own file in each directory() output it made (its modification time).
SNAKEMAKE_STAMP = ".snakemake_timestamp"


def unrecorded_files(folder: str | os.PathLike[str]) -> list[str]:
    """What a folder holds beside what its marker records clothreg writing there (your
    notes, say): everything in a folder without a marker; nothing in one whose files are
    not recorded (filled file by file, or an older clothreg's), which cannot be told."""
    folder = Path(folder)
    record = read_marker(folder)
    if record is not None and (not record or record["files"] is None):
        return []
    listed = set(record["files"]) if record else set()
    return sorted(set(_written_files(folder)) - listed - {SNAKEMAKE_STAMP})


def _written_files(folder: Path) -> list[str]:
    """Every file and folder under ``folder`` but the marker, relative, in POSIX form."""
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                  if p.name != OUTPUT_MARKER or p.parent != folder)


def _described(command: str | None) -> str:
    return f"clothreg {command}" if command else "clothreg (from Python)"


def _marked_problem(path: Path, replaced: bool) -> str | None:
    """Why the marked folder ``path`` may not be replaced (or written into) without
    ``overwrite``, or None. Nothing but the marker in it: nothing is lost, any command may.
    An old marker (no record): written into as before (that deletes nothing, and a killed
    training of an older results tree resumes), replaced never: what it holds cannot be
    told from what the tool wrote, so refused safely."""
    present = _written_files(path)
    if not present:
        return None
    record = read_marker(path)
    if not record:
        return "was made by an earlier clothreg, which did not record what it wrote" \
            if replaced else None
    if record["command"] != COMMAND.get():
        return f"was made by {_described(record['command'])}, not {_described(COMMAND.get())}"
    if not replaced or record["files"] is None:  # a folder its command fills: written into
        return None
    foreign = sorted(set(present) - set(record["files"]))
    if foreign:
        more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
        return f"holds {foreign[0]}{more}, which {_described(record['command'])} did not write"
    return None


def _umask_mode(base: int) -> int:
    """``base`` as open()/mkdir() would apply it under the process umask. mkstemp and
    mkdtemp create 0600/0700 entries, which would hide results from a cluster group."""
    umask = os.umask(0)
    os.umask(umask)
    return base & ~umask


# The host in a temporary's name, after the writer's PID (no dots: one field of the name).
HOST = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname().split(".")[0]) or "host"


def _temp_prefix(name: str) -> str:
    """``.<name>.<pid>-<host>.``, the start of a temporary's name (mkstemp or mkdtemp adds
    random letters and the suffix): a SIGKILL skips the ``finally`` that removes it, and
    this says whose it is (:func:`_remove_stale`)."""
    return f".{name}.{os.getpid()}-{HOST}."


def _writer_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (OSError, OverflowError):  # another user's process (EPERM), or no valid PID
        return False
    return False


def _remove_stale(folder: Path, name: str, suffixes: tuple[str, ...], is_dir: bool) -> None:
    """Remove the temporaries that writers of ``name`` on this host left when killed:
    only entries of exactly :func:`_temp_prefix`'s pattern and one of ``suffixes``, of the
    kind written (file or folder, never a link), whose writer process is gone."""
    pattern = re.compile(re.escape(f".{name}.") + r"([1-9][0-9]*)" + re.escape(f"-{HOST}.")
                         + r"[a-z0-9_]+(?:" + "|".join(map(re.escape, suffixes)) + ")")
    try:  # listdir: half the time of scandir in a folder of thousands of meshes
        names = [n for n in os.listdir(folder) if n.startswith(f".{name}.")]
    except OSError:
        return
    for entry in (folder / n for n in names):
        match = pattern.fullmatch(entry.name)
        if not match or not _writer_gone(int(match.group(1))) or entry.is_symlink():
            continue
        with contextlib.suppress(OSError):
            if is_dir and entry.is_dir():
                shutil.rmtree(entry)
            elif not is_dir and entry.is_file():
                entry.unlink()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary sibling path; rename it onto ``path`` only on success, and then
    remove the temporaries of ``path`` that killed writers left.

    The temporary name keeps the final suffix, so writers that infer the format
    from the extension (numpy, pandas, trimesh, imageio) behave as for ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = f".tmp{path.suffix}"
    fd, tmp_name = tempfile.mkstemp(prefix=_temp_prefix(path.stem), suffix=suffix,
                                    dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.chmod(tmp, _umask_mode(0o666))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    _remove_stale(path.parent, path.stem, (suffix,), is_dir=False)


def _contains(folder: Path, path: Path) -> bool:
    return folder == path or folder in path.parents


def check_output_dir(path: str | os.PathLike[str],
                     inputs: tuple[str | os.PathLike[str] | None, ...] = (),
                     overwrite: bool = False, replaced: bool = True) -> Path:
    """Refuse, before any work, an output folder whose replacement would lose what the
    tool did not make; returns its absolute path.

    Refused always: an existing file, a symbolic link, the working directory or a folder
    around it, an input or a folder inside or around one, a place that cannot be written
    (the folder written into, or where it is made). Refused unless ``overwrite``:
    an existing folder that holds anything and has no :data:`OUTPUT_MARKER`. ``replaced``:
    whether the command replaces the folder (or writes into it), for the message.
    """
    given = path
    path = Path(os.path.abspath(path))
    if path.is_symlink():
        raise InputError(f"{given}: output folder is a symbolic link; give the folder itself")
    if path.exists() and not path.is_dir():
        raise InputError(f"{given}: exists and is not a folder")
    real = path.resolve()
    for source in (Path(p) for p in inputs if p is not None):
        source_real = source.resolve()
        if _contains(real, source_real):
            fate = "would replace" if replaced else "holds"
            raise InputError(f"{given}: the output folder {fate} the input {source}")
        if _contains(source_real, real):
            raise InputError(f"{given}: the output folder lies inside the input {source}")
    if _contains(real, Path.cwd().resolve()):
        raise InputError(f"{given}: the output folder is (or holds) the working directory; "
                         "give a new folder")
    action = "replace it" if replaced else "write into it"
    if not overwrite and path.is_dir() and (path / OUTPUT_MARKER).is_file():
        problem = _marked_problem(path, replaced)
        if problem:
            raise InputError(f"{given}: folder {problem}; give a new folder, or --overwrite "
                             f"to {action}")
    elif not overwrite and path.is_dir() and any(path.iterdir()):
        raise InputError(f"{given}: folder exists, is not empty and was not made by "
                         f"clothreg; give a new folder, or --overwrite to {action}")
    # written into: the folder itself; replaced or made: a temporary sibling is renamed
    _check_writable(given, path if path.is_dir() and not replaced else _nearest_existing(path))
    return path


def _nearest_existing(path: Path) -> Path:
    """The closest existing folder above ``path``: where its missing parents are made."""
    return next(p for p in path.parents if p.exists())


def _check_writable(given: str | os.PathLike[str], folder: Path) -> None:
    """Refuse before the work an output that cannot be written (else it fails at the
    end, naming a hidden temporary instead of ``given``)."""
    if not folder.is_dir():
        raise InputError(f"{given}: {folder} is a file, not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{given}: cannot write in {folder} (permission denied)")


def check_output_file(path: str | os.PathLike[str], suffixes: tuple[str, ...],
                      inputs: tuple[str | os.PathLike[str] | None, ...] = (),
                      overwrite: bool = False) -> Path:
    """Refuse, before any work, an output file of the wrong type or place: another
    suffix than ``suffixes`` (any, when empty), an existing folder, an input, an existing
    file (unless ``overwrite``), or a folder that cannot be made or written. Returns its
    absolute path."""
    given = path
    path = Path(os.path.abspath(path))
    if suffixes and path.suffix.lower() not in suffixes:
        raise InputError(f"{given}: the output must be a {' or '.join(suffixes)} file")
    if path.is_dir():
        raise InputError(f"{given}: is a folder; give the output file's name")
    if path.exists() and not path.is_file():  # a device or pipe: renaming onto it replaces it
        raise InputError(f"{given}: is not a regular file; give the output file's name")
    for source in (Path(p) for p in inputs if p is not None):
        if source.resolve() == path.resolve():
            raise InputError(f"{given}: the output would overwrite the input {source}")
        if _contains(source.resolve(), path.resolve()):
            raise InputError(f"{given}: the output lies inside the input {source}")
    if path.exists() and not overwrite:
        raise InputError(f"{given}: exists; give a new file name, or --overwrite to replace it")
    _check_writable(given, _nearest_existing(path))
    return path


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike[str], overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary sibling folder; it replaces ``path`` only on success.

    ``path`` must pass :func:`check_output_dir` (an existing folder is replaced only if
    the tool made it, or with ``overwrite``); the new folder carries the marker.
    """
    path = check_output_dir(path, overwrite=overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=_temp_prefix(path.name), suffix=".tmp",
                                dir=path.parent))
    try:
        yield tmp
        write_marker(tmp, _written_files(tmp))
        os.chmod(tmp, _umask_mode(0o777))
        _replace_dir(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    # what killed writers left (their new folder, or the old one set aside): this one is in place
    _remove_stale(path.parent, path.name, (".tmp", ".old"), is_dir=True)


def open_output_dir(path: str | os.PathLike[str],
                    inputs: tuple[str | os.PathLike[str] | None, ...] = (),
                    overwrite: bool = False) -> Path:
    """An output folder filled file by file (each written with :func:`atomic_path`), so
    that a killed run keeps what it finished: checked by :func:`check_output_dir`, never
    emptied. It gets the marker when new or empty, never when it holds the user's files
    (``overwrite``): a marked folder is one a later command may replace whole."""
    path = check_output_dir(path, inputs, overwrite=overwrite, replaced=False)
    fresh = not path.exists() or not any(path.iterdir())
    path.mkdir(parents=True, exist_ok=True)
    if fresh:
        write_marker(path, None)
    return path


def _replace_dir(new: Path, path: Path) -> None:
    """Rename ``new`` onto ``path``; an old folder there is moved aside first and deleted
    only once the new one is in place. An empty one (the user's, maybe with its own
    permissions or group) is kept and filled instead."""
    if not path.exists():
        os.replace(new, path)
        return
    if not any(path.iterdir()):
        _move_entries(new, path)
        return
    old = Path(tempfile.mkdtemp(prefix=_temp_prefix(path.name), suffix=".old",
                                dir=path.parent))
    os.replace(path, old)
    try:
        os.replace(new, path)
    except OSError:
        os.replace(old, path)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _move_entries(new: Path, path: Path) -> None:
    """Move what ``new`` holds into ``path``: the marker first (a run killed halfway leaves a
    folder its rerun may replace), then the rest in the order it was written (the files
    later stages read, written last, arrive last)."""
    entries = sorted((e for e in new.iterdir() if e.name != OUTPUT_MARKER),
                     key=lambda e: e.stat().st_mtime_ns)
    for entry in [new / OUTPUT_MARKER, *entries]:
        os.replace(entry, path / entry.name)
    new.rmdir()


def save_npy(path: str | os.PathLike[str], array: np.ndarray) -> None:
    import numpy as np

    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, array)


def save_npz(path: str | os.PathLike[str], **arrays: np.ndarray) -> None:
    import numpy as np

    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)


def save_parquet(path: str | os.PathLike[str], frame: pd.DataFrame) -> None:
    with atomic_path(path) as tmp:
        frame.to_parquet(tmp, index=False)


def save_json(path: str | os.PathLike[str], data: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


def save_text(path: str | os.PathLike[str], text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
