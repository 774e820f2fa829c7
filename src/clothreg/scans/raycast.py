"""An independent depth reference: open3d's ``RaycastingScene`` on the same mesh and rig
(used to check the OpenGL renderer, and as a fallback where no OpenGL platform exists)."""

from __future__ import annotations

import numpy as np

from clothreg.scans.rig import CameraRig


def raycast_depth(vertices: np.ndarray, faces: np.ndarray, rig: CameraRig) -> np.ndarray:
    """[C, H, W] float32 z-depth (mm, 0 where the ray misses)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
    # create_rays_pinhole puts pixel i's centre at i + 0.5 (unlike create_from_depth_image).
    k = o3d.core.Tensor(rig.intrinsic_matrix)
    depths = np.zeros((rig.num_cameras, rig.height, rig.width), np.float32)
    for i, extrinsic in enumerate(rig.extrinsics_cv):
        rays = scene.create_rays_pinhole(k, o3d.core.Tensor(extrinsic), rig.width, rig.height)
        t_hit = scene.cast_rays(rays)["t_hit"].numpy()
        rays = rays.numpy()
        forward = rig.poses_cv[i, :3, 2]
        hit = np.isfinite(t_hit)
        # z-depth = the hit's distance along the optical axis, whatever the ray's length.
        z = t_hit * (rays[..., 3:] @ forward)
        depths[i][hit] = z[hit]
    return depths
