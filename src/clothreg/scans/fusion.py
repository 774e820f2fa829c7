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


def fuse_depths(depths: np.ndarray, rig: CameraRig, num_points: int, voxel_mm: float,
                rng: np.random.Generator, normal_neighbours: int = 16,
                where: str = "scan") -> tuple[np.ndarray, np.ndarray]:
    """(points [P,3], unit normals [P,3]) float32 of the fused scan; P = ``num_points``."""
    import open3d as o3d

    points, views = backproject(depths, rig)
    if len(points) == 0:
        raise InputError(f"{where}: the camera rig sees nothing (every depth image is empty): "
                         "check scans.rig (distance, intrinsics, up axis)")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    # The colour channel carries each point's direction to its camera through the voxel
    # averaging: the mean of the seeing cameras' directions still lies on the seen side.
    cloud.colors = o3d.utility.Vector3dVector(views)
    if voxel_mm > 0:
        cloud = cloud.voxel_down_sample(voxel_mm)
    count = len(cloud.points)
    if count < num_points:
        raise InputError(f"{where}: the rig sees only {count} points after fusion, fewer than "
                         f"scans.points={num_points}: move the cameras closer, raise the image "
                         "resolution or lower scans.voxel_mm")
    keep = np.sort(rng.choice(count, size=num_points, replace=False))
    cloud = cloud.select_by_index(keep)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(normal_neighbours))
    normals = np.asarray(cloud.normals)
    flip = np.einsum("ij,ij->i", normals, np.asarray(cloud.colors)) < 0
    normals[flip] *= -1.0
    return np.asarray(cloud.points, dtype=np.float32), normals.astype(np.float32)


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
