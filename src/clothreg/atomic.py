"""Atomic outputs: write under a temporary name in the same folder, then rename.

A killed job therefore never leaves a half-written file (or folder) that looks
complete to Snakemake or to a later stage. A stage with several outputs writes those the
later stages read last: past a checkpoint Snakemake reruns a killed job only when one of
them is missing (docs/slurm.md).

Output folders carry a marker file (:data:`OUTPUT_MARKER`): a folder the tool made is
replaced on a rerun, but a folder of the user's that holds anything is never deleted
unless ``overwrite`` is asked for, and an output is never an input or a folder around one.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from clothreg.errors import InputError

OUTPUT_MARKER = ".clothreg-output"
MARKER_TEXT = "Made by clothreg; a rerun replaces this folder and everything in it.\n"


def _umask_mode(base: int) -> int:
    """``base`` as open()/mkdir() would apply it under the process umask. mkstemp and
    mkdtemp create 0600/0700 entries, which would hide results from a cluster group."""
    umask = os.umask(0)
    os.umask(umask)
    return base & ~umask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary sibling path; rename it onto ``path`` only on success.

    The temporary name keeps the final suffix, so writers that infer the format
    from the extension (numpy, pandas, trimesh, imageio) behave as for ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}",
                                    dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.chmod(tmp, _umask_mode(0o666))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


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
    if (not overwrite and path.is_dir() and not (path / OUTPUT_MARKER).is_file()
            and any(path.iterdir())):
        action = "replace it" if replaced else "write into it"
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
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        (tmp / OUTPUT_MARKER).write_text(MARKER_TEXT)
        os.chmod(tmp, _umask_mode(0o777))
        _replace_dir(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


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
        (path / OUTPUT_MARKER).write_text(MARKER_TEXT)
    return path


def _replace_dir(new: Path, path: Path) -> None:
    """Rename ``new`` onto ``path``; an old folder there is moved aside first and deleted
    only once the new one is in place."""
    if not path.exists():
        os.replace(new, path)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
    os.replace(path, old)
    try:
        os.replace(new, path)
    except OSError:
        os.replace(old, path)
        raise
    shutil.rmtree(old, ignore_errors=True)


def save_npy(path: str | os.PathLike[str], array: np.ndarray) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, array)


def save_npz(path: str | os.PathLike[str], **arrays: np.ndarray) -> None:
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
