"""Two result trees file by file.

:func:`diff_outputs` walks two ``results/<run>/`` folders and reports every file that is
missing on one side or whose content differs (arrays, tables, JSON, images, text;
exactly, or within a float tolerance). Logs, the MLflow store and values that are
wall-clock measurements (keys such as ``wall_s``, ``elapsed``, ``timestamp``) are left out:
they differ between two runs by nature.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from clothreg.errors import InputError

# Never compared: logs, the MLflow store and its artifacts, lock and temporary files.
IGNORED_PARTS = {"logs", "mlartifacts", "mlflow_spool", ".snakemake", "__pycache__",
                 "benchmarks"}
IGNORED_NAMES = re.compile(r"(^mlflow\.db.*|\.lock$|\.log$|\.html$|^\.)")
# Keys/columns holding measurements of the machine rather than results.
VOLATILE_KEY = re.compile(
    r"(wall|elapsed|duration|timestamp|seconds|per_second|per_sec|throughput|peak_mem|"
    r"hostname|run_id|runtime|(^|[._])(time|date|host|pid|created|started|finished)$|"
    r"_s$|_sec$|_ms$|"
    # Where a killed training took up again: how the run went, not what it gave (a
    # resumed prior is the uninterrupted one bit for bit: tests/test_slurm.py).
    r"resumed_from|"
    # Checksums of files that are compared themselves: they change with the timings
    # written inside those files (a bundle's sha256 of its models' config.json).
    r"^sha256$)", re.IGNORECASE)
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}
TEXT_SUFFIXES = {".obj", ".txt", ".yaml", ".yml", ".md", ".ply", ".mtl"}
TABLE_SUFFIXES = {".csv": ",", ".tsv": "\t"}
# torch checkpoints: compared by content, since every torch.save writes a random
# serialization id into the archive (the bytes of two identical saves differ).
TORCH_SUFFIXES = {".pt", ".pth", ".ckpt"}


@dataclass(frozen=True)
class Tolerance:
    """Float tolerance of a comparison; ``Tolerance()`` = bit for bit."""

    rtol: float = 0.0
    atol: float = 0.0
    # Images: largest allowed per-pixel difference (0..255) when not exact.
    pixel: int = 0

    @property
    def exact(self) -> bool:
        return self.rtol == 0.0 and self.atol == 0.0 and self.pixel == 0


def _tracked_files(root: Path) -> set[str]:
    files = set()
    for path in root.rglob("*"):
        rel = path.relative_to(root)
        if (path.is_file() and not IGNORED_PARTS.intersection(rel.parts[:-1])
                and not IGNORED_NAMES.search(rel.name)):
            files.add(rel.as_posix())
    return files


def _arrays_differ(a: np.ndarray, b: np.ndarray, tol: Tolerance) -> str | None:
    if a.shape != b.shape or a.dtype != b.dtype:
        return f"shape/dtype {a.shape} {a.dtype} vs {b.shape} {b.dtype}"
    if a.dtype.kind in "fc" and not tol.exact:
        close = np.isclose(a, b, rtol=tol.rtol, atol=tol.atol, equal_nan=True)
        if not close.all():
            err = np.abs(a.astype(np.float64) - b.astype(np.float64))
            return f"{(~close).sum()} of {a.size} values differ (max abs {np.nanmax(err):.3g})"
        return None
    same = np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
    if not same:
        if a.dtype.kind in "biufc":
            err = np.abs(a.astype(np.float64) - b.astype(np.float64))
            return f"{int((a != b).sum())} of {a.size} values differ (max abs {np.nanmax(err):.3g})"
        return f"{int((a != b).sum())} of {a.size} values differ"
    return None


def _values_differ(a: Any, b: Any, tol: Tolerance, where: str = "") -> str | None:
    """Recursive comparison of JSON-like values, skipping volatile keys."""
    if isinstance(a, dict) and isinstance(b, dict):
        keys = {k for k in set(a) | set(b) if not VOLATILE_KEY.search(str(k))}
        for key in sorted(keys, key=str):
            if key not in a or key not in b:
                return f"{where}{key}: only on one side"
            diff = _values_differ(a[key], b[key], tol, f"{where}{key}.")
            if diff:
                return diff
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where.rstrip('.')}: length {len(a)} vs {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            diff = _values_differ(x, y, tol, f"{where}{i}.")
            if diff:
                return diff
        return None
    if hasattr(a, "detach") and hasattr(b, "detach"):  # torch tensors
        diff = _arrays_differ(a.detach().cpu().numpy(), b.detach().cpu().numpy(), tol)
        return f"{where.rstrip('.')}: {diff}" if diff else None
    numbers = (int, float)
    if (isinstance(a, numbers) and isinstance(b, numbers) and not isinstance(a, bool)
            and not isinstance(b, bool)):
        if a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a)
                      and math.isnan(b)):
            return None
        if not tol.exact and math.isclose(a, b, rel_tol=tol.rtol, abs_tol=tol.atol):
            return None
        return f"{where.rstrip('.')}: {a!r} vs {b!r}"
    return None if a == b else f"{where.rstrip('.')}: {a!r} vs {b!r}"


def _tables_differ(a: pd.DataFrame, b: pd.DataFrame, tol: Tolerance) -> str | None:
    cols_a = [c for c in a.columns if not VOLATILE_KEY.search(str(c))]
    cols_b = [c for c in b.columns if not VOLATILE_KEY.search(str(c))]
    if cols_a != cols_b:
        return f"columns {cols_a} vs {cols_b}"
    if len(a) != len(b):
        return f"{len(a)} vs {len(b)} rows"
    for col in cols_a:
        x, y = a[col], b[col]
        if pd.api.types.is_numeric_dtype(x) and pd.api.types.is_numeric_dtype(y):
            diff = _arrays_differ(x.to_numpy(), y.to_numpy(), tol)
        else:
            same = x.astype(str).to_numpy() == y.astype(str).to_numpy()
            diff = None if same.all() else f"{(~same).sum()} values differ"
        if diff:
            return f"column {col}: {diff}"
    return None


def _texts_differ(a: str, b: str, tol: Tolerance) -> str | None:
    if a == b:
        return None
    if tol.exact:
        lines_a, lines_b = a.splitlines(), b.splitlines()
        for i, (x, y) in enumerate(zip(lines_a, lines_b, strict=False)):
            if x != y:
                return f"line {i + 1} differs"
        return f"{len(lines_a)} vs {len(lines_b)} lines"
    tokens_a, tokens_b = a.split(), b.split()
    if len(tokens_a) != len(tokens_b):
        return f"{len(tokens_a)} vs {len(tokens_b)} tokens"
    for x, y in zip(tokens_a, tokens_b, strict=True):
        if x == y:
            continue
        try:
            if math.isclose(float(x), float(y), rel_tol=tol.rtol, abs_tol=tol.atol):
                continue
        except ValueError:
            pass
        return f"token {x!r} vs {y!r}"
    return None


def _load_arrays(path: Path) -> dict[str, np.ndarray]:
    from clothreg.io.read import load_npy, load_npz

    if path.suffix == ".npy":
        return {"": load_npy(path)}
    if path.suffix == ".npz":
        return load_npz(path)
    from safetensors.numpy import load_file

    return load_file(path)


def _files_differ(a: Path, b: Path, tol: Tolerance) -> str | None:
    suffix = a.suffix.lower()
    if a.read_bytes() == b.read_bytes():
        return None
    if suffix in {".npy", ".npz", ".safetensors"}:
        arrays_a, arrays_b = _load_arrays(a), _load_arrays(b)
        if sorted(arrays_a) != sorted(arrays_b):
            return f"arrays {sorted(arrays_a)} vs {sorted(arrays_b)}"
        for key in sorted(k for k in arrays_a if not VOLATILE_KEY.search(k)):
            diff = _arrays_differ(arrays_a[key], arrays_b[key], tol)
            if diff:
                return f"{key + ': ' if key else ''}{diff}"
        return None
    if suffix == ".parquet":
        return _tables_differ(pd.read_parquet(a), pd.read_parquet(b), tol)
    if suffix in TABLE_SUFFIXES:
        sep = TABLE_SUFFIXES[suffix]
        return _tables_differ(pd.read_csv(a, sep=sep), pd.read_csv(b, sep=sep), tol)
    if suffix == ".json":
        return _values_differ(json.loads(a.read_text()), json.loads(b.read_text()), tol)
    if suffix in TORCH_SUFFIXES:
        import torch

        return _values_differ(torch.load(a, weights_only=True), torch.load(b, weights_only=True),
                              tol)
    if suffix in IMAGE_SUFFIXES:
        from PIL import Image

        pixels_a = np.asarray(Image.open(a)).astype(np.int16)
        pixels_b = np.asarray(Image.open(b)).astype(np.int16)
        if pixels_a.shape != pixels_b.shape:
            return f"image size {pixels_a.shape} vs {pixels_b.shape}"
        worst = int(np.abs(pixels_a - pixels_b).max())
        return None if worst <= tol.pixel else f"pixels differ by up to {worst}"
    if suffix in TEXT_SUFFIXES:
        return _texts_differ(a.read_text(errors="replace"), b.read_text(errors="replace"), tol)
    return "bytes differ"


def diff_outputs(dir_a: str | os.PathLike[str], dir_b: str | os.PathLike[str],
                 tol: Tolerance = Tolerance()) -> list[str]:
    """Every difference between two result trees, one line each (empty = the same)."""
    root_a, root_b = Path(dir_a), Path(dir_b)
    for root in (root_a, root_b):
        if not root.is_dir():
            raise InputError(f"{root}: not a directory")
    files_a, files_b = _tracked_files(root_a), _tracked_files(root_b)
    diffs = [f"{rel}: only in {root_a}" for rel in sorted(files_a - files_b)]
    diffs += [f"{rel}: only in {root_b}" for rel in sorted(files_b - files_a)]
    for rel in sorted(files_a & files_b):
        try:
            diff = _files_differ(root_a / rel, root_b / rel, tol)
        except (OSError, ValueError) as exc:
            diff = f"cannot compare ({exc})"
        if diff:
            diffs.append(f"{rel}: {diff}")
    return diffs
