"""Reading a user's scan file and per-vertex coarse targets, checked: a clear message
for an empty, non-finite, metre-scale or degenerate scan."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from clothreg.errors import InputError
from clothreg.io.read import load_npy

MIN_SCAN_POINTS = 100
MIN_EXTENT_MM = 5.0
MAX_COORDINATE_MM = 1e7  # 10 km from the origin: beyond, the units or the file are wrong
# Scanner meshes, whose surface is sampled; a PLY is one when it has faces.
MESH_SCAN_SUFFIXES = (".obj", ".stl", ".off", ".glb")


def read_scan(path: str | os.PathLike[str], max_points: int = 8192,
              seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points and normals of a scan file: at most ``max_points`` of them (a seeded subset),
    the normals estimated with open3d on that subset when the file has none."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: scan file does not exist")
    if path.suffix.lower() in MESH_SCAN_SUFFIXES or ply_faces(path):
        cloud = mesh_surface_cloud(path, max_points, seed)
    else:
        if path.suffix.lower() == ".ply":
            check_ply_complete(path)
        # Open3D's own warning (coloured, on stdout) would precede the line below
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points, dtype=np.float64)
    if len(points) == 0:
        raise InputError(f"{path}: no points could be read (an empty scan, or not a valid "
                         f"{path.suffix.lstrip('.').upper() or 'scan'} file)")
    if not np.isfinite(points).all():
        raise InputError(f"{path}: the scan has NaN or inf coordinates")
    largest = float(np.abs(points).max())
    if largest > MAX_COORDINATE_MM:
        raise InputError(f"{path}: a coordinate of {largest:.3g} mm, beyond "
                         f"{MAX_COORDINATE_MM:.0e} mm (10 km): wrong units or a corrupt file")
    extent = float(np.ptp(points, axis=0).max())
    if extent < MIN_EXTENT_MM:
        raise InputError(f"{path}: the scan is {extent:.3g} units across; clothreg expects "
                         "millimetres (a garment is hundreds of mm): convert the scan from metres")
    if len(points) < MIN_SCAN_POINTS:
        raise InputError(f"{path}: only {len(points)} points; at least {MIN_SCAN_POINTS} needed")
    variances = np.linalg.eigvalsh(np.cov(points.T))  # ascending
    if variances[1] < 1e-6 * variances[2]:
        raise InputError(f"{path}: the scan's points lie on a line, not on a surface")
    if len(points) > max_points:  # first, so that a dense scan's normals cost what a light one's do
        keep = np.sort(np.random.default_rng(seed).choice(len(points), max_points,
                                                          replace=False))
        cloud = cloud.select_by_index(keep)
    if not cloud.has_normals():
        spacing = float(np.mean(cloud.compute_nearest_neighbor_distance()))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=8 * spacing,
                                                                    max_nn=30))
    return (np.asarray(cloud.points, dtype=np.float64),
            np.asarray(cloud.normals, dtype=np.float64))


def ply_header(path: Path) -> tuple[list[list[str]], int]:
    """The words of each line of a PLY file's header, and the header's length in bytes
    (no lines for a file that is not a PLY)."""
    with open(path, "rb") as fh:
        head = fh.read(65536)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return [], 0
    newline = head.find(b"\n", end)
    lines = head[:end].decode("ascii", errors="replace").splitlines()
    return [line.split() for line in lines], newline + 1 if newline >= 0 else len(head)


def ply_faces(path: Path) -> int:
    """The face count a PLY file's header declares (0 for a point cloud, or not a PLY)."""
    if path.suffix.lower() != ".ply":
        return 0
    for words in ply_header(path)[0]:
        if words[:2] == ["element", "face"] and len(words) == 3 and words[2].isdigit():
            return int(words[2])
    return 0


# Bytes of each PLY property type.
PLY_TYPE_BYTES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
                  "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
                  "float": 4, "float32": 4, "double": 8, "float64": 8}


def ply_data_bytes(lines: list[list[str]]) -> int | None:
    """The least number of bytes the elements of a binary PLY header take (a list
    property counts its length field only); None for a header it cannot tell."""
    total = row = count = 0
    for words in lines:
        if words[:1] == ["element"] and len(words) == 3 and words[2].isdigit():
            total, row, count = total + row * count, 0, int(words[2])
        elif words[:2] == ["property", "list"] and len(words) == 5:
            row += PLY_TYPE_BYTES.get(words[2], 0)
        elif words[:1] == ["property"] and len(words) == 3:
            if words[1] not in PLY_TYPE_BYTES:
                return None
            row += PLY_TYPE_BYTES[words[1]]
    return total + row * count


def check_ply_complete(path: Path) -> None:
    """Refuse a file without a PLY header, and a binary PLY shorter than its header says:
    Open3D reads that one with zeros for the missing points (a cloud at the origin,
    failing hours later as a wrong scale).
    Written here because no reader at hand checks it cheaply: trimesh would, by reading
    the whole file a second time (46 MB for a 2M-point scan)."""
    lines, start = ply_header(path)
    if not lines:  # else Open3D's PLY reader prints its own complaint first
        raise InputError(f"{path}: not a PLY file (no header from 'ply' to 'end_header')")
    if not any(words[:2] == ["format", "binary_little_endian"] or
               words[:2] == ["format", "binary_big_endian"] for words in lines):
        return
    needed = ply_data_bytes(lines)
    size = path.stat().st_size - start
    if needed is not None and size < needed:
        raise InputError(f"{path}: truncated or corrupt PLY file ({size} bytes of data, its "
                         f"header declares at least {needed})")


def mesh_surface_cloud(path: Path, count: int, seed: int = 0) -> Any:
    """An open3d point cloud of ``count`` points spread evenly over a mesh file's surface
    (seeded), with its faces' normals: a scanner mesh's vertices crowd where its
    triangles are small. A file without faces gives its vertices, without normals."""
    import open3d as o3d
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise InputError(f"{path}: cannot read the mesh ({exc})") from None
    vertices = np.asarray(getattr(mesh, "vertices", np.empty((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(mesh, "faces", np.empty((0, 3))))
    cloud = o3d.geometry.PointCloud()
    if len(faces) == 0 or not np.isfinite(vertices).all() or not mesh.area > 0:
        cloud.points = o3d.utility.Vector3dVector(vertices.reshape(-1, 3))
        return cloud  # read_scan's checks name what is wrong with these points
    points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
    cloud.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
    cloud.normals = o3d.utility.Vector3dVector(mesh.face_normals[face_index])
    return cloud


def read_targets(path: str | os.PathLike[str], n_vertices: int) -> np.ndarray:
    """Per-vertex coarse targets: a mesh in the template's topology or an [V, 3] .npy."""
    path = Path(path)
    if path.suffix == ".npy":
        targets = load_npy(path, "coarse targets")
    else:
        from clothreg.ingest import read_frame

        targets = read_frame(path)[0]
    if targets.shape != (n_vertices, 3):
        raise InputError(f"{path}: targets have shape {targets.shape}, the template has "
                         f"{n_vertices} vertices")
    if not np.isfinite(targets).all():
        raise InputError(f"{path}: the coarse targets have NaN or inf coordinates")
    return targets
