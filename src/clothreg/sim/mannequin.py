"""An articulated mannequin of capsules and ellipsoids with body-shape parameters.

Frame: metres, z up, the body faces +y, "_l" limbs on the +x side. A pose is a dict of
joint rotations in degrees, ``{"joint": (rx, ry, rz)}`` applied as ``Rz @ Rx @ Ry`` in
the parent's frame, plus ``"root_pos"`` (an offset, metres). For "_r" joints the angles
are mirrored through the body's sagittal plane, so one set of numbers means the same
movement on either side. Rest (all zeros) is the T-pose: arms along ±x, legs down.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial.transform import Rotation

from clothreg.errors import ConfigError

# Joint tree of the reference body (1.75 m): parent, offset from the parent (metres).
# Lateral offsets scale with sqrt(girth), every offset with height.
JOINTS: dict[str, tuple[str | None, tuple[float, float, float]]] = {
    "pelvis": (None, (0.0, 0.0, 0.95)),
    "spine": ("pelvis", (0.0, 0.0, 0.10)),
    "chest": ("spine", (0.0, 0.0, 0.17)),
    "neck": ("chest", (0.0, 0.0, 0.21)),
    "head": ("neck", (0.0, 0.0, 0.11)),
    "shoulder_l": ("chest", (0.19, 0.0, 0.19)),
    "elbow_l": ("shoulder_l", (0.28, 0.0, 0.0)),
    "wrist_l": ("elbow_l", (0.25, 0.0, 0.0)),
    "hip_l": ("pelvis", (0.09, 0.0, -0.05)),
    "knee_l": ("hip_l", (0.0, 0.0, -0.43)),
    "ankle_l": ("knee_l", (0.0, 0.0, -0.42)),
}
for _name in [n for n in JOINTS if n.endswith("_l")]:
    _parent, _offset = JOINTS[_name]
    JOINTS[_name[:-2] + "_r"] = (_parent[:-2] + "_r" if _parent.endswith("_l") else _parent,
                                 (-_offset[0], _offset[1], _offset[2]))

# Geoms: name -> (type, joint it moves with, shape). Shapes in reference metres:
# ellipsoid: center offset from the joint and semi-axes (x, y girth-scaled; z height);
# capsule: from this joint to a child joint, radius (girth-scaled); sphere: offset, radius.
GEOMS: dict[str, tuple] = {
    "pelvis": ("ellipsoid", "pelvis", (0.0, 0.0, 0.0), (0.17, 0.11, 0.10)),
    "abdomen": ("ellipsoid", "spine", (0.0, 0.0, 0.05), (0.14, 0.10, 0.12)),
    "chest": ("ellipsoid", "chest", (0.0, 0.0, 0.08), (0.16, 0.11, 0.155)),
    "neck": ("capsule", "neck", "head", 0.05),
    "head": ("ellipsoid", "head", (0.0, 0.01, 0.08), (0.08, 0.095, 0.11)),
}
for _side, _s in (("l", 1.0), ("r", -1.0)):
    GEOMS.update({
        f"upper_arm_{_side}": ("capsule", f"shoulder_{_side}", f"elbow_{_side}", 0.046),
        f"forearm_{_side}": ("capsule", f"elbow_{_side}", f"wrist_{_side}", 0.037),
        f"hand_{_side}": ("sphere", f"wrist_{_side}", (_s * 0.07, 0.0, 0.0), 0.045),
        f"thigh_{_side}": ("capsule", f"hip_{_side}", f"knee_{_side}", 0.072),
        f"shin_{_side}": ("capsule", f"knee_{_side}", f"ankle_{_side}", 0.05),
        f"foot_{_side}": ("ellipsoid", f"ankle_{_side}", (0.0, 0.06, -0.03), (0.045, 0.11, 0.04)),
    })

GEOM_TYPES = {"sphere": 2, "capsule": 3, "ellipsoid": 4}  # MuJoCo's mjtGeom codes


@dataclass(frozen=True)
class Subject:
    name: str
    height: float  # scale of every length (1 = 1.75 m)
    girth: float  # scale of radii and widths

    def _offset(self, joint: str) -> np.ndarray:
        offset = np.asarray(JOINTS[joint][1], dtype=np.float64) * self.height
        offset[0] *= np.sqrt(self.girth)
        return offset

    def rest_joints(self) -> dict[str, np.ndarray]:
        return {name: frame[:3, 3] for name, frame in self.forward({}).items()}

    def forward(self, pose: dict) -> dict[str, np.ndarray]:
        """World 4x4 transform of every joint for a pose (see the module docstring)."""
        frames: dict[str, np.ndarray] = {}
        rotations = joint_rotations(pose)
        for (name, (parent, _)), rotation in zip(JOINTS.items(), rotations, strict=True):
            local = np.eye(4)
            local[:3, :3] = rotation
            local[:3, 3] = self._offset(name)
            if parent is None:
                local[:3, 3] += np.asarray(pose.get("root_pos", (0.0, 0.0, 0.0)))
                frames[name] = local
            else:
                frames[name] = frames[parent] @ local
        return frames

    @cached_property
    def geom_table(self) -> list[tuple[str, int, str, np.ndarray, np.ndarray, np.ndarray]]:
        """(name, type, joint, local pos, local quat wxyz, MuJoCo size) of every geom."""
        rest = self.rest_joints()
        table = []
        for name, spec in GEOMS.items():
            kind, joint = spec[0], spec[1]
            quat = np.array([1.0, 0.0, 0.0, 0.0])
            if kind == "capsule":
                axis = rest[spec[2]] - rest[joint]
                length = float(np.linalg.norm(axis))
                pos = 0.5 * axis  # rest joint frames are unrotated: local = world offset
                rot, _ = Rotation.align_vectors([axis / length], [[0.0, 0.0, 1.0]])
                quat = np.roll(rot.as_quat(), 1)
                size = np.array([spec[3] * self.girth, 0.5 * length, 0.0])
            elif kind == "ellipsoid":
                pos = np.asarray(spec[2]) * self.height
                semi = np.asarray(spec[3], dtype=np.float64)
                size = semi * np.array([self.girth, self.girth, self.height])
            else:
                pos = np.asarray(spec[2]) * self.height
                size = np.array([spec[3] * self.girth, 0.0, 0.0])
            table.append((name, GEOM_TYPES[kind], joint, pos, quat, size))
        return table

    def geom_poses(self, pose: dict) -> tuple[np.ndarray, np.ndarray]:
        """World positions [G, 3] and quaternions (wxyz) [G, 4] of the geoms."""
        frames = self.forward(pose)
        pos, world = [], []
        for _, _, joint, local_pos, _, _ in self.geom_table:
            frame = frames[joint]
            pos.append(frame[:3, :3] @ local_pos + frame[:3, 3])
            world.append(frame[:3, :3])
        # One stacked Rotation for all geoms: scipy's per-object overhead, not the
        # arithmetic, made this a fifth of every simulation step.
        rot = Rotation.from_matrix(np.stack(world)) * self._geom_local_rotations
        return np.asarray(pos), np.roll(rot.as_quat(), 1, axis=1)

    @cached_property
    def _geom_local_rotations(self) -> Rotation:
        """The geoms' local orientations (:attr:`geom_table`), fixed for the subject."""
        return Rotation.from_quat(np.roll([g[4] for g in self.geom_table], -1, axis=1))

    # Measurements the sewing patterns are cut to (rest pose).
    def chest_radii(self) -> np.ndarray:
        return np.asarray(GEOMS["chest"][3]) * np.array([self.girth, self.girth, self.height])

    def upper_arm_radius(self) -> float:
        return GEOMS["upper_arm_l"][3] * self.girth

    def neck_radius(self) -> float:
        return GEOMS["neck"][3] * self.girth

    def waist_height(self) -> float:
        return float(self.rest_joints()["spine"][2] - 0.02 * self.height)

    def waist_radii(self) -> np.ndarray:
        """Half width/depth of the body at the waist (the abdomen/pelvis junction)."""
        return np.asarray(GEOMS["abdomen"][3][:2]) * 0.9 * self.girth

    def hip_radii(self) -> np.ndarray:
        return np.asarray(GEOMS["pelvis"][3][:2]) * self.girth


# The "_r" joints' y and z angles are mirrored (module docstring).
_MIRRORED = np.array([name.endswith("_r") for name in JOINTS])


def joint_rotations(pose: dict) -> np.ndarray:
    """Rz @ Rx @ Ry of every joint of :data:`JOINTS`, in its order: [J, 3, 3]."""
    angles = np.deg2rad(np.array([pose.get(name, (0.0, 0.0, 0.0)) for name in JOINTS],
                                 dtype=np.float64))
    rx, ry, rz = angles.T
    ry, rz = np.where(_MIRRORED, -ry, ry), np.where(_MIRRORED, -rz, rz)
    return (Rotation.from_euler("z", rz[:, None]) * Rotation.from_euler("x", rx[:, None])
            * Rotation.from_euler("y", ry[:, None])).as_matrix()


# Subjects for the cross-subject experiment: height and girth differ.
SUBJECTS: dict[str, Subject] = {s.name: s for s in (
    Subject("subject_00", 1.00, 1.00),
    Subject("subject_01", 0.94, 0.92),
    Subject("subject_02", 1.06, 1.04),
    Subject("subject_03", 0.98, 1.12),
    Subject("subject_04", 1.03, 0.96),
)}


def get_subject(name: str) -> Subject:
    if name not in SUBJECTS:
        raise ConfigError(f"unknown subject {name!r}; known subjects: {', '.join(SUBJECTS)}")
    return SUBJECTS[name]


def envelope_subject() -> Subject:
    """The body garments are cut for: reference height, the largest girth of all subjects."""
    return Subject("envelope", 1.0, max(s.girth for s in SUBJECTS.values()))


def signed_distance(points: np.ndarray, types: np.ndarray, sizes: np.ndarray,
                    pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Approximate signed distance [N] of points [N, 3] to the union of the geoms.

    Exact for spheres and capsules; for ellipsoids the usual first-order estimate
    ``k0 (k0 - 1) / k1`` (good near the surface, which is all the quality check needs).
    """
    best = np.full(len(points), np.inf)
    for g in range(len(types)):
        rot = Rotation.from_quat(np.roll(quat[g], -1)).as_matrix()
        local = (points - pos[g]) @ rot
        if types[g] == GEOM_TYPES["sphere"]:
            d = np.linalg.norm(local, axis=1) - sizes[g, 0]
        elif types[g] == GEOM_TYPES["capsule"]:
            z = np.clip(local[:, 2], -sizes[g, 1], sizes[g, 1])
            d = np.linalg.norm(local - np.stack([0 * z, 0 * z, z], 1), axis=1) - sizes[g, 0]
        else:
            r = sizes[g]
            k0 = np.linalg.norm(local / r, axis=1)
            k1 = np.maximum(np.linalg.norm(local / (r * r), axis=1), 1e-12)
            d = k0 * (k0 - 1.0) / k1
        best = np.minimum(best, d)
    return best
