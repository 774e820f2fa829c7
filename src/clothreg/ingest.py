"""Ingestion: a folder of per-frame meshes in the template's vertex order -> dataset format.

Every check runs before anything is written, so bad input leaves no output.
"""

from __future__ import annotations

import hashlib
import os
import re
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import trimesh
from tqdm import tqdm

from clothreg.atomic import check_output_dir
from clothreg.dataset import GarmentData, write_garment
from clothreg.errors import ClothregWarning, InputError
from clothreg.io.obj import read_obj
from clothreg.io.read import read_csv, read_parquet
from clothreg.template import Template

UNIT_SCALE_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
MESH_SUFFIXES = (".obj", ".ply")
# A garment in millimetres is hundreds of units across; under this it is surely metres,
# and over MAX_EXTENT_MM (10 m) the --units are wrong (millimetres read as metres).
MIN_EXTENT_MM = 5.0
MAX_EXTENT_MM = 1e4
# A garment name becomes file and folder names: no separators, spaces or leading dot.
GARMENT_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
# No capture lies farther than 10 km from its origin: beyond, the units or the file are wrong.
MAX_COORDINATE_MM = 1e7
PATTERN_HINT = "select the frame files with --pattern (e.g. --pattern 'frame_*.ply')"


def _natural_key(path: Path) -> list[object]:
    return [int(tok) if tok.isdigit() else tok for tok in re.split(r"(\d+)", path.name)]


def list_frame_files(frames_dir: str | os.PathLike[str], pattern: str | None = None,
                     template: str | os.PathLike[str] | None = None) -> list[Path]:
    """The frame meshes of ``frames_dir`` in natural order: every .obj/.ply, or the files
    matching the glob ``pattern``. The template itself is never taken for a frame."""
    frames_dir = Path(frames_dir)
    if not frames_dir.is_dir():
        raise InputError(f"{frames_dir}: frames directory does not exist")
    if pattern is None:
        candidates = (p for p in frames_dir.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    else:
        candidates = (p for p in frames_dir.glob(pattern) if p.suffix.lower() in MESH_SUFFIXES)
    files = sorted((p for p in candidates if p.is_file()), key=_natural_key)
    outside = [p for p in files if not p.resolve().is_relative_to(frames_dir.resolve())]
    if outside:
        raise InputError(f"{outside[0]}: the pattern {pattern!r} reaches outside the frames "
                         f"directory {frames_dir}")
    if not files:
        which = f"matching {pattern!r}" if pattern else ".obj or .ply frame meshes"
        raise InputError(f"{frames_dir}: no {which} in this directory")
    if template is not None and Path(template).is_file():
        for path in files:
            if path.samefile(template):
                raise InputError(f"{path}: this is the template, not a frame; move it out of "
                                 f"the frames folder or {PATTERN_HINT}")
    return files


def read_frame(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertex positions (file order) and faces, if the file has any."""
    if path.suffix.lower() == ".obj":
        obj = read_obj(path)
        return obj.vertices, obj.faces if len(obj.faces) else None
    try:
        mesh = trimesh.load(path, process=False, maintain_order=True)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise InputError(f"{path}: cannot read PLY file ({exc})") from exc
    vertices = np.asarray(getattr(mesh, "vertices", np.empty((0, 3))), dtype=np.float64)
    faces = getattr(mesh, "faces", None)
    if len(vertices) == 0:
        raise InputError(f"{path}: no vertices")
    return vertices, None if faces is None or len(faces) == 0 else np.asarray(faces)


def check_frame(path: Path, vertices: np.ndarray, faces: np.ndarray | None,
                template: Template) -> None:
    if len(vertices) != template.n_vertices:
        raise InputError(f"{path}: {len(vertices)} vertices, but the template has "
                         f"{template.n_vertices} (frames must be in the template's topology; "
                         f"if this file is not a frame, {PATTERN_HINT})")
    if faces is not None and not np.array_equal(faces, template.faces):
        raise InputError(f"{path}: face list does not match the template's "
                         f"({_face_difference(faces, template.faces)})")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        raise InputError(f"{path}: {bad} vertices have NaN or inf coordinates")


def _face_difference(faces: np.ndarray, expected: np.ndarray) -> str:
    if faces.shape != expected.shape:
        return f"{len(faces)} faces vs {len(expected)}"
    first = int(np.flatnonzero((faces != expected).any(axis=1))[0])
    return f"face {first} is {faces[first].tolist()}, the template's {expected[first].tolist()}"


def check_coordinates(vertices_mm: np.ndarray, where: str) -> None:
    largest = float(np.abs(vertices_mm).max())
    if largest > MAX_COORDINATE_MM:
        raise InputError(f"{where}: a coordinate of {largest:.3g} mm, beyond "
                         f"{MAX_COORDINATE_MM:.0e} mm (10 km): wrong --units or a corrupt file")


def check_units(extent: float, units: str, where: str) -> None:
    extent_mm = extent * UNIT_SCALE_TO_MM[units]
    if extent_mm < MIN_EXTENT_MM:
        raise InputError(f"{where}: garment extent is {extent:.3g} {units}, too small for "
                         "millimetres; the data look like metres: pass --units m")
    if extent_mm > MAX_EXTENT_MM:
        raise InputError(f"{where}: garment extent is {extent:.3g} {units} "
                         f"({extent_mm / 1000:.3g} m), more than any garment; check --units")


def read_frame_table(table: str | os.PathLike[str] | None, files: list[Path]) -> pd.DataFrame:
    """Frame rows; clip/subject come from an optional CSV/parquet keyed by file name."""
    frames = pd.DataFrame({"frame": np.arange(len(files)), "clip": "default",
                           "subject": "default", "source": [p.name for p in files]})
    if table is None:
        return frames
    table = Path(table)
    read = read_parquet if table.suffix == ".parquet" else read_csv
    info = read(table, "frame table")
    key = "source" if "source" in info.columns else "file"
    if key not in info.columns:
        raise InputError(f"{table}: frame table needs a 'source' (or 'file') column")
    info = info.assign(source=info[key].map(lambda s: Path(str(s)).name))
    repeated = info["source"][info["source"].duplicated()]
    if len(repeated):
        raise InputError(f"{table}: {info['source'].eq(repeated.iloc[0]).sum()} rows for frame "
                         f"file {repeated.iloc[0]} (one row per frame file)")
    info = info.set_index("source")
    unknown = sorted(set(frames["source"]) - set(info.index))
    if unknown:
        raise InputError(f"{table}: no row for frame file {unknown[0]}")
    for column in ("clip", "subject", "extrapolation"):
        if column in info.columns:
            frames[column] = frames["source"].map(info[column]).to_numpy()
    return frames


def check_duplicate(path: Path, vertices: np.ndarray, seen: dict[bytes, Path],
                    strict: bool) -> None:
    """Warn about (or, ``strict``, refuse) a frame with exactly the vertices of an earlier one."""
    digest = hashlib.blake2b(np.ascontiguousarray(vertices, dtype=np.float64).tobytes(),
                             digest_size=16).digest()
    first = seen.setdefault(digest, path)
    if first == path:
        return
    message = f"{path}: the same vertices as {first.name} (a duplicated frame)"
    if strict:
        raise InputError(message)
    warnings.warn(message, ClothregWarning, stacklevel=2)


def ingest(frames_dir: str | os.PathLike[str], template_path: str | os.PathLike[str],
           out_dir: str | os.PathLike[str], table: str | os.PathLike[str] | None = None,
           units: str = "mm", garment: str | None = None, pattern: str | None = None,
           strict: bool = False, overwrite: bool = False) -> GarmentData:
    """Validate every input, then write the garment folder atomically.

    ``pattern`` (a glob) selects the frame files; duplicated frames are a warning, or an
    error with ``strict``; an existing ``out_dir`` is replaced only if clothreg made it
    (or with ``overwrite``), and never when it is, holds or lies in an input.
    """
    if units not in UNIT_SCALE_TO_MM:
        raise InputError(f"unknown units {units!r}; use one of {sorted(UNIT_SCALE_TO_MM)}")
    if garment is not None and not GARMENT_NAME.fullmatch(garment):
        raise InputError(f"--garment {garment!r}: use letters, digits, '_', '-' and '.' only "
                         "(it names files and folders)")
    check_output_dir(out_dir, inputs=(frames_dir, template_path, table), overwrite=overwrite)
    scale = UNIT_SCALE_TO_MM[units]
    template = Template.from_obj(template_path)
    check_coordinates(template.vertices * scale, str(template_path))
    check_units(float(np.ptp(template.vertices, axis=0).max()), units, str(template_path))
    files = list_frame_files(frames_dir, pattern, template_path)
    frame_table = read_frame_table(table, files)
    vertices = np.empty((len(files), template.n_vertices, 3), dtype=np.float32)
    seen: dict[bytes, Path] = {}
    for i, path in enumerate(tqdm(files, desc="ingest", unit="frame")):
        frame_vertices, faces = read_frame(path)
        check_frame(path, frame_vertices, faces, template)
        check_coordinates(frame_vertices * scale, str(path))
        check_units(float(np.ptp(frame_vertices, axis=0).max()), units, str(path))
        check_duplicate(path, frame_vertices, seen, strict)
        vertices[i] = frame_vertices * scale
    data = GarmentData(
        template=template.with_vertices(template.vertices * scale),
        vertices=vertices,
        frames=frame_table,
        meta={"garment": garment or Path(out_dir).name, "source": str(frames_dir),
              "source_units": units},
    )
    write_garment(out_dir, data, overwrite=overwrite)
    return data
