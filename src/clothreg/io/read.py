"""Reading a file the user (or an earlier stage) gave: the errors a corrupt, truncated
or unreadable file raises become one :class:`InputError` naming the file.

Only the families that reading raises are converted (OSError, truncated archives,
malformed JSON, numpy/pyarrow/safetensors parse errors, missing keys of a stored
format), and only inside the ``with`` block around the read itself.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import zipfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from clothreg.errors import ClothregError, InputError


def _read_errors() -> tuple[type[BaseException], ...]:
    errors: list[type[BaseException]] = [OSError, EOFError, ValueError, KeyError,
                                         zipfile.BadZipFile, pickle.UnpicklingError]
    try:
        from safetensors import SafetensorError

        errors.append(SafetensorError)
    except ImportError:  # safetensors is a dependency; keep the reader usable without it
        pass
    return tuple(errors)


def describe(exc: BaseException) -> str:
    """A short, one-line description of a read error."""
    if isinstance(exc, FileNotFoundError):  # pandas' carries only the path
        return "no such file"
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    if isinstance(exc, KeyError):
        return f"no entry {exc}"
    text = " ".join(str(exc).split())
    return text[:300] or type(exc).__name__


@contextlib.contextmanager
def reading(path: str | os.PathLike[str], what: str = "file") -> Iterator[None]:
    """Turn the errors of reading ``path`` inside the block into :class:`InputError`."""
    try:
        yield
    except ClothregError:
        raise
    except _read_errors() as exc:
        raise InputError(f"{path}: cannot read {what} ({describe(exc)})") from exc


def read_json(path: str | os.PathLike[str], what: str = "JSON file") -> Any:
    with reading(path, what):
        return json.loads(Path(path).read_text())


# The first bytes of an .npy array and of an .npz (zip) archive, by ``archive``. numpy
# takes any other file for a pickle (misleading for a text file), and reads either one as
# the other kind of object, which fails later as a traceback.
NUMPY_MAGIC = {False: (b"\x93NUMPY", "an .npy array"), True: (b"PK", "an .npz archive")}


def check_numpy_magic(path: str | os.PathLike[str], what: str, archive: bool = False) -> None:
    """Refuse a file that is not an .npy array (``archive``: not an .npz archive)."""
    magic, kind = NUMPY_MAGIC[archive]
    with reading(path, what), open(path, "rb") as fh:
        head = fh.read(len(magic))
    if head != magic:
        raise InputError(f"{path}: cannot read {what} (not {kind})")


def load_npy(path: str | os.PathLike[str], what: str = "array", **kwargs: Any) -> np.ndarray:
    check_numpy_magic(path, what)
    with reading(path, what):
        return np.load(path, allow_pickle=False, **kwargs)


def load_npz(path: str | os.PathLike[str], what: str = "archive") -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file, read at once (a truncated member fails here)."""
    check_numpy_magic(path, what, archive=True)
    with reading(path, what), np.load(path, allow_pickle=False) as data:
        return {name: data[name] for name in data.files}


def read_parquet(path: str | os.PathLike[str], what: str = "table",
                 required: Iterable[str] = (), **kwargs: Any) -> Any:
    """A parquet table that has the ``required`` columns. A folder is refused: pandas reads
    it as a partitioned dataset, an empty table without them."""
    import pandas as pd

    if Path(path).is_dir():
        raise InputError(f"{path}: a folder, not a {what} (a .parquet file)")
    with reading(path, what):
        table = pd.read_parquet(path, **kwargs)
    return _with_columns(table, path, what, required)


def read_csv(path: str | os.PathLike[str], what: str = "table",
             required: Iterable[str] = ()) -> Any:
    """A CSV table that has the ``required`` columns."""
    import pandas as pd

    with reading(path, what):
        table = pd.read_csv(path)
    return _with_columns(table, path, what, required)


def _with_columns(table: Any, path: str | os.PathLike[str], what: str,
                  required: Iterable[str]) -> Any:
    missing = [column for column in required if column not in table.columns]
    if missing:
        raise InputError(f"{path}: {what} lacks columns {missing}")
    return table


def load_maps(path: str | os.PathLike[str], resolution: int) -> np.ndarray:
    """The normalised training maps [N, 3, R, R] of ``bake_uv`` (checked, memory-mapped)."""
    maps = load_npy(path, "maps", mmap_mode="r")
    if maps.ndim != 4 or maps.shape[1:] != (3, resolution, resolution):
        raise InputError(f"{path}: maps have shape {maps.shape}, expected "
                         f"[N, 3, {resolution}, {resolution}] (the layout's resolution)")
    if len(maps) == 0:
        raise InputError(f"{path}: no training maps")
    if not np.isfinite(maps).all():
        raise InputError(f"{path}: maps contain NaN or inf")
    return maps
