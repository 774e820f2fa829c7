"""The camera rig of the synthetic capture: cameras around the garment at mid height and
one above it (paper, supplementary: seven depth images "from side and top views").

Pure numpy. Poses are camera-to-world; ``poses_gl`` use OpenGL axes (x right, y up,
looking down -z, as pyrender wants), ``poses_cv`` OpenCV axes (x right, y down, looking
down +z, as open3d wants). Pixel ``i`` spans [i, i+1): its centre is at ``i + 0.5``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from clothreg.errors import ConfigError
from clothreg.scans.settings import RigSettings

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
AXES = {"x": 0, "y": 1, "z": 2}
# Where no config and no dataset meta say otherwise: the simulator's (MuJoCo) z-up.
DEFAULT_UP = "z"
@dataclass(frozen=True, eq=False)
class CameraRig:
    poses_gl: np.ndarray  # [C, 4, 4] camera -> world, OpenGL axes
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    znear: float
    zfar: float

    @property
    def num_cameras(self) -> int:
        return len(self.poses_gl)

    @property
    def poses_cv(self) -> np.ndarray:
        return self.poses_gl @ GL_TO_CV

    @property
    def extrinsics_cv(self) -> np.ndarray:
        """[C, 4, 4] world -> camera, OpenCV axes."""
        return np.linalg.inv(self.poses_cv)

    @property
    def centers(self) -> np.ndarray:
        return self.poses_gl[:, :3, 3]

    @property
    def intrinsic_matrix(self) -> np.ndarray:
        """3x3 K for pixel centres at ``i + 0.5``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def intrinsic_matrix_integer_centres(self) -> np.ndarray:
        """K for libraries (open3d) that put pixel ``i``'s centre at ``i``."""
        k = self.intrinsic_matrix
        k[0, 2] -= 0.5
        k[1, 2] -= 0.5
        return k

    def backproject(self, depth: np.ndarray, camera: int) -> np.ndarray:
        """Pure-numpy back-projection of one z-depth image (0 = empty) to world points."""
        rows, cols = np.nonzero(depth > 0)
        z = depth[rows, cols].astype(np.float64)
        cam = np.stack([(cols + 0.5 - self.cx) / self.fx * z,
                        (rows + 0.5 - self.cy) / self.fy * z, z], axis=1)
        pose = self.poses_cv[camera]
        return cam @ pose[:3, :3].T + pose[:3, 3]

    def storage_arrays(self) -> dict[str, np.ndarray]:
        intr = np.tile([self.fx, self.fy, self.cx, self.cy], (self.num_cameras, 1))
        return {"camera_poses": self.poses_cv.astype(np.float64),
                "intrinsics": intr.astype(np.float64),
                "image_size": np.array([self.width, self.height], dtype=np.int64)}


def parse_axis(name: str) -> np.ndarray:
    """'z', '+y', '-x' ... -> unit vector."""
    text = str(name).strip().lower()
    sign = -1.0 if text.startswith("-") else 1.0
    axis = text.lstrip("+-")
    if axis not in AXES:
        raise ConfigError(f"scans.rig.up_axis: {name!r} is not one of x, y, z, -x, -y, -z, auto")
    vector = np.zeros(3)
    vector[AXES[axis]] = sign
    return vector


def resolve_up_axis(setting: str, meta: Mapping[str, Any] | None = None) -> tuple[str, str]:
    """(axis, where it came from): the config, else the dataset's ``meta['up_axis']``,
    else the simulator's z-up."""
    if setting and setting != "auto":
        parse_axis(setting)
        return setting, "config"
    if meta and meta.get("up_axis"):
        parse_axis(meta["up_axis"])
        return str(meta["up_axis"]), "dataset meta"
    return DEFAULT_UP, "default"


def look_at_gl(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world pose (OpenGL axes) at ``eye`` looking at ``target``."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ConfigError("camera looks along its up vector")
    right = right / np.linalg.norm(right)
    true_up = np.cross(right, forward)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, true_up, -forward, eye
    return pose


def horizontal_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane orthogonal to ``up``."""
    seed = np.eye(3)[int(np.argmin(np.abs(up)))]
    a = seed - up * (seed @ up)
    a = a / np.linalg.norm(a)
    return a, np.cross(up, a)


def build_rig(mean_vertices: np.ndarray, settings: RigSettings,
              up_axis: str | None = None) -> CameraRig:
    """The rig around the (normalised) mean shape, aimed at its bounding-box centre."""
    s = settings  # its ranges checked when it was made (RigSettings.check)
    vertices = np.asarray(mean_vertices, dtype=np.float64)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    center = (lo + hi) / 2.0
    radius = float(np.linalg.norm(vertices - center, axis=1).max())
    if s.distance_mm <= radius:
        raise ConfigError(f"scans.rig.distance_mm={s.distance_mm:g} puts the cameras inside the "
                          f"garment's bounding sphere (radius {radius:.0f} mm)")
    up = parse_axis(up_axis or (s.up_axis if s.up_axis != "auto" else DEFAULT_UP))
    a, b = horizontal_basis(up)
    elevation = np.deg2rad(s.elevation_deg)
    poses = []
    for k in range(s.side_cameras):
        theta = np.deg2rad(s.azimuth_offset_deg) + 2.0 * np.pi * k / s.side_cameras
        direction = np.cos(elevation) * (np.cos(theta) * a + np.sin(theta) * b)
        poses.append(look_at_gl(center + s.distance_mm * (direction + np.sin(elevation) * up),
                                center, up))
    if s.top_cameras:
        poses.append(look_at_gl(center + s.distance_mm * up, center, a))
    # Frames deform away from the mean: keep a generous depth range around it, but a near
    # plane far from zero, as the 24-bit depth buffer's precision falls with z^2 / znear.
    znear = max(0.05 * s.distance_mm, s.distance_mm - 1.5 * radius)
    return CameraRig(poses_gl=np.stack(poses), fx=float(s.fx), fy=float(s.fy),
                     cx=s.width / 2.0, cy=s.height / 2.0, width=int(s.width),
                     height=int(s.height), znear=znear, zfar=s.distance_mm + 2.5 * radius)
