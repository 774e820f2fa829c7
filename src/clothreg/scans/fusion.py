"""Fusion of a rig's depth images into one partial scan with open3d.

Back-project every depth image (what a camera sees is already occlusion-resolved by the
z-buffer), merge, voxel-downsample, sub-sample to exactly P points, estimate normals and
orient each toward the camera(s) that saw it.
"""

from __future__ import annotations

import numpy as np

from clothreg.errors import InputError
from clothreg.scans.rig import CameraRig


def check_mesh(vertices: np.ndarray, faces: np.ndarray, where: str) -> None:
    """Refuse meshes that cannot give a scan: empty, non-finite, or of zero area."""
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.size == 0 or faces.size == 0:
        raise InputError(f"{where}: empty mesh ({len(vertices)} vertices, {len(faces)} faces)")
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"{where}: mesh arrays have shapes {vertices.shape} and {faces.shape}")
    if not np.isfinite(vertices).all():
        raise InputError(f"{where}: mesh vertices contain NaN or inf")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(f"{where}: face indices outside 0..{len(vertices) - 1}")
    tri = vertices[faces].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not area.sum() > 1e-6:
        raise InputError(f"{where}: degenerate mesh (total area {area.sum():.3g} mm^2)")


def backproject(depths: np.ndarray, rig: CameraRig) -> tuple[np.ndarray, np.ndarray]:
    """World points of every depth image and, per point, the unit direction to its camera."""
    import open3d as o3d

    k = rig.intrinsic_matrix_integer_centres
    intrinsic = o3d.camera.PinholeCameraIntrinsic(rig.width, rig.height, k[0, 0], k[1, 1],
                                                  k[0, 2], k[1, 2])
    points, views = [], []
    for depth, extrinsic, center in zip(depths, rig.extrinsics_cv, rig.centers, strict=True):
        cloud = o3d.geometry.PointCloud.create_from_depth_image(
            o3d.geometry.Image(np.ascontiguousarray(depth, np.float32)), intrinsic, extrinsic,
            depth_scale=1.0, depth_trunc=np.finfo(np.float32).max)
        p = np.asarray(cloud.points)
        to_camera = center - p
        points.append(p)
        views.append(to_camera / np.linalg.norm(to_camera, axis=1, keepdims=True))
    return np.concatenate(points), np.concatenate(views)


# Pixels whose surface is seen more obliquely than this (or that straddle a depth edge)
# give no point: their depth and normal are the least reliable, as with a real sensor.
MAX_GRAZING_DEG = 80.0
NORMAL_METHODS = ("image", "knn")


def image_points_and_normals(depths: np.ndarray, rig: CameraRig
                             ) -> tuple[np.ndarray, np.ndarray]:
    """World points and unit normals of every depth image, normals from the image itself
    (open3d vertex and normal maps) and oriented toward the camera that took it."""
    import open3d as o3d

    k = o3d.core.Tensor(rig.intrinsic_matrix_integer_centres)
    max_slope = np.tan(np.deg2rad(MAX_GRAZING_DEG))
    min_facing = np.cos(np.deg2rad(MAX_GRAZING_DEG))
    width = rig.width
    points, normals = [], []
    for depth, pose in zip(depths, rig.poses_cv, strict=True):
        depth = np.ascontiguousarray(depth, np.float32)
        seen = np.flatnonzero(depth.ravel() > 0)
        if len(seen) == 0:
            continue
        vertex_map = o3d.t.geometry.Image(o3d.core.Tensor(depth)).create_vertex_map(k, 0.0)
        normal_map = vertex_map.create_normal_map(0.0)
        # Work on the seen pixels only. The normal map differentiates towards the right
        # and lower neighbours: refuse pixels whose step to either is steeper than the
        # grazing limit (depth edges) or that have no such neighbour.
        flat = np.append(depth.ravel(), 0.0)  # index -1 reads "nothing there"
        z = flat[seen]
        right = np.where(seen % width < width - 1, seen + 1, -1)
        below = np.where(seen + width < depth.size, seen + width, -1)
        step = np.maximum(np.abs(flat[right] - z), np.abs(flat[below] - z))
        ok = (flat[right] > 0) & (flat[below] > 0) & (step <= max_slope * z / rig.fx)
        seen = seen[ok]
        p = vertex_map.as_tensor().numpy().reshape(-1, 3)[seen]
        n = normal_map.as_tensor().numpy().reshape(-1, 3)[seen]
        # Orient toward the camera (the origin of its frame); drop grazing views.
        facing = -np.einsum("ij,ij->i", n, p) / np.linalg.norm(p, axis=1)
        n[facing < 0] *= -1.0
        keep = np.abs(facing) >= min_facing
        rotation = pose[:3, :3].astype(np.float32)
        points.append(p[keep] @ rotation.T + pose[:3, 3].astype(np.float32))
        normals.append(n[keep] @ rotation.T)
    if not points:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return (np.concatenate(points).astype(np.float64),
            np.concatenate(normals).astype(np.float64))


def voxel_average(points: np.ndarray, channels: np.ndarray,
                  voxel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean point and mean channel (e.g. normal) of every occupied voxel.

    Our own rather than open3d's ``voxel_down_sample`` (the same averaging, on a grid
    anchored at the cloud's minimum): a sort and bincounts take half open3d's time here,
    and this step runs on every raw point of every frame.
    """
    cells = np.floor(points / voxel_mm).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    values = np.concatenate([points, channels], axis=1)
    means = np.stack([np.bincount(inverse, values[:, c], len(counts)) for c in range(6)], 1)
    means /= counts[:, None]
    return means[:, :3], means[:, 3:]


def _one_per_cell(points: np.ndarray, cell_mm: float) -> np.ndarray:
    """Index of one point in (nearly) every occupied ``cell_mm`` cell: the last one.

    Cells are hashed into a table of 4x as many slots as points instead of sorted
    (np.unique): linear time; the rare collision merges two cells, which only makes the
    spread a little less even.
    """
    cells = np.floor(points / cell_mm).astype(np.int64)
    key = (cells[:, 0] * 73856093) ^ (cells[:, 1] * 19349663) ^ (cells[:, 2] * 83492791)
    slot = key % (4 * len(points) + 1)
    table = np.empty(4 * len(points) + 1, dtype=np.int64)
    table[slot] = np.arange(len(points))  # the last write wins
    return np.flatnonzero(table[slot] == np.arange(len(points)))


def stratified_choice(points: np.ndarray, candidates: np.ndarray, count: int, cell_mm: float,
                      rng: np.random.Generator, refinements: int = 1) -> np.ndarray:
    """``count`` of the ``candidates`` (indices into ``points``), spread over space: one
    random point per cell, the cell sized so that about ``count`` cells are occupied
    (from ``cell_mm``, refined ``refinements`` times), then random others or a random
    subset to make up the count exactly.

    More even than a plain random choice (clumps and gaps), so the same number of points
    covers more of the surface, as a capture system's even sampling would.
    """
    order = rng.permutation(candidates)
    ordered = points[order]
    spread = order[_one_per_cell(ordered, cell_mm)]
    for _ in range(refinements):
        # Occupied cells of a surface scale as 1 / cell^2.
        cell_mm *= float(np.sqrt(len(spread) / count)) * 0.98
        spread = order[_one_per_cell(ordered, cell_mm)]
    if len(spread) >= count:
        return np.sort(rng.choice(spread, size=count, replace=False))
    rest = np.setdiff1d(order, spread, assume_unique=True)
    return np.sort(np.concatenate([spread, rng.choice(rest, size=count - len(spread),
                                                      replace=False)]))


def fuse_depths(depths: np.ndarray, rig: CameraRig, num_points: int, voxel_mm: float,
                rng: np.random.Generator, normal_neighbours: int = 16,
                where: str = "scan", normals: str = "image") -> tuple[np.ndarray, np.ndarray]:
    """(points [P,3], unit normals [P,3]) float32 of the fused scan; P = ``num_points``.

    ``normals="image"``: from each depth image (fast); ``"knn"``: open3d's estimate on
    the fused cloud with ``normal_neighbours`` neighbours. Either way each normal points
    toward the camera(s) that saw the point.
    """
    if normals not in NORMAL_METHODS:
        raise ValueError(f"normals={normals!r}; expected one of {NORMAL_METHODS}")
    if not np.any(depths > 0):
        raise InputError(f"{where}: the camera rig sees nothing (every depth image is empty): "
                         "check scans.rig (distance, intrinsics, up axis)")
    if normals == "image":
        points, directions = image_points_and_normals(depths, rig)
    else:
        points, directions = backproject(depths, rig)
    # The averaged channel: for "knn" each point's direction to its camera (the mean of
    # the seeing cameras' directions still lies on the seen side), for "image" the
    # oriented image normals.
    if voxel_mm > 0:
        points, directions = voxel_average(points, directions, voxel_mm)
    length = np.linalg.norm(directions, axis=1)
    # A voxel holding both sides of a thin fold averages opposite normals away: drop it.
    usable = np.flatnonzero(length > 0.5)
    if len(usable) < num_points // 2:
        raise InputError(f"{where}: the rig sees only {len(usable)} points after fusion, under "
                         f"half of scans.points={num_points}: move the cameras closer, raise "
                         "the image resolution or lower scans.voxel_mm")
    if len(usable) < num_points:
        # A frame that hides much of the garment (e.g. a high kick): keep every fused point
        # and repeat random ones, so that every scan of a set has P points.
        extra = rng.choice(usable, size=num_points - len(usable), replace=True)
        keep = np.sort(np.concatenate([usable, extra]))
    else:
        # Cells holding about one of P points: the fused voxels tile the seen surface at
        # about voxel_mm spacing, so P cells of that surface are sqrt(n / P) voxels wide.
        cell = max(voxel_mm, 1.0) * np.sqrt(len(usable) / num_points)
        keep = stratified_choice(points, usable, num_points, cell, rng)
    fused_points = points[keep]
    oriented = directions[keep] / length[keep, None]
    if normals == "knn":
        import open3d as o3d

        view = oriented
        sub = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(fused_points))
        sub.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(normal_neighbours))
        oriented = np.asarray(sub.normals)
        oriented[np.einsum("ij,ij->i", oriented, view) < 0] *= -1.0
    return fused_points.astype(np.float32), oriented.astype(np.float32)


def reestimate_normals(points: np.ndarray, reference_normals: np.ndarray,
                       normal_neighbours: int = 16) -> np.ndarray:
    """Normals of a (noisy) cloud, each oriented like the reference normal of its point."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(normal_neighbours))
    normals = np.asarray(cloud.normals)
    flip = np.einsum("ij,ij->i", normals, reference_normals) < 0
    normals[flip] *= -1.0
    return normals.astype(np.float32)
