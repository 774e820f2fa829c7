"""A Wavefront OBJ reader/writer that keeps UV wedges.

Written by hand because the mesh libraries (trimesh, open3d) either split a
vertex at every UV seam or merge its UVs, and both break the template's vertex
order that every frame of a dataset refers to.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clothreg.atomic import atomic_path
from clothreg.errors import InputError


@dataclass(frozen=True)
class ObjData:
    """Raw content of an OBJ file: positions, UVs and per-corner indices."""

    vertices: np.ndarray  # [V, 3] float64
    uvs: np.ndarray  # [T, 2] float64 (may be empty)
    faces: np.ndarray  # [F, 3] int64, indices into vertices
    face_uvs: np.ndarray | None  # [F, 3] int64, indices into uvs, None without UVs


def _corner(token: str, n_v: int, n_vt: int) -> tuple[int, int | None]:
    parts = token.split("/")
    v = int(parts[0])
    vt = int(parts[1]) if len(parts) > 1 and parts[1] else None
    v = v - 1 if v > 0 else n_v + v
    if vt is not None:
        vt = vt - 1 if vt > 0 else n_vt + vt
    return v, vt


def read_obj(path: str | os.PathLike[str]) -> ObjData:
    """Read an OBJ of triangles, keeping the separate ``v/vt`` indices of each corner."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read OBJ file ({exc})") from exc
    vertices: list[list[float]] = []
    uvs: list[list[float]] = []
    faces: list[list[int]] = []
    face_uvs: list[list[int | None]] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        try:
            if fields[0] == "v":
                vertices.append([float(x) for x in fields[1:4]])
            elif fields[0] == "vt":
                uvs.append([float(x) for x in fields[1:3]])
            elif fields[0] == "f":
                if len(fields) != 4:
                    raise InputError(f"{path}:{line_no}: face with {len(fields) - 1} corners; "
                                     "only triangles are supported (triangulate the mesh first)")
                corners = [_corner(tok, len(vertices), len(uvs)) for tok in fields[1:]]
                faces.append([c[0] for c in corners])
                face_uvs.append([c[1] for c in corners])
        except ValueError as exc:
            raise InputError(f"{path}:{line_no}: cannot parse {fields[0]!r} line ({exc})") from exc
    if not vertices:
        raise InputError(f"{path}: no vertices")
    v = np.asarray(vertices, dtype=np.float64)
    if v.shape[1] != 3:
        raise InputError(f"{path}: vertex lines need 3 coordinates")
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise InputError(f"{path}: a face refers to a vertex that does not exist")
    has_uv = bool(face_uvs) and all(i is not None for row in face_uvs for i in row)
    ft = np.asarray(face_uvs, dtype=np.int64).reshape(-1, 3) if has_uv else None
    if ft is not None and ft.size and (ft.min() < 0 or ft.max() >= len(uvs)):
        raise InputError(f"{path}: a face refers to a UV coordinate that does not exist")
    return ObjData(v, np.asarray(uvs, dtype=np.float64).reshape(-1, 2), f, ft)


def write_obj(path: str | os.PathLike[str], vertices: np.ndarray, faces: np.ndarray,
              uvs: np.ndarray | None = None, face_uvs: np.ndarray | None = None) -> None:
    """Write triangles (with per-corner UVs when given) atomically."""
    lines = ["# written by clothreg"]
    lines += [f"v {x:.10g} {y:.10g} {z:.10g}" for x, y, z in np.asarray(vertices, dtype=np.float64)]
    if uvs is not None and face_uvs is not None:
        lines += [f"vt {u:.10g} {v:.10g}" for u, v in np.asarray(uvs, dtype=np.float64)]
        lines += [f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}"
                  for (a, b, c), (ta, tb, tc) in zip(faces, face_uvs, strict=True)]
    else:
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
