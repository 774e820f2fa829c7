"""The MuJoCo model: a flex shell garment on a kinematically driven mannequin.

Cloth: one ``flexcomp`` (dim 2) with shell ``<elasticity elastic2d="both">`` (membrane
and bending), integrated with ``integrator="discrete"`` (MuJoCo refuses flex elasticity
under the implicit integrators). Its reference (unstressed) configuration is the sewn,
inflated garment. Mannequin: one heavy free body per geom whose pose *and velocity* are
overwritten every step from the clip's kinematics, so contacts see a moving body
(friction drags the cloth) while the cloth cannot push the body away. A skirt's waist
vertices are held to the pelvis by ``connect`` equalities.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from clothreg.sim.mannequin import Subject
from clothreg.sim.patterns import GarmentMesh

BODY_BITS = {"contype": 2, "conaffinity": 1}  # body geoms never collide with each other
CLOTH_BITS = {"contype": 1, "conaffinity": 2}


@dataclass(frozen=True)
class Material:
    young: float  # Pa
    poisson: float
    thickness: float  # m
    density: float  # kg / m^2
    damping: float  # elasticity (Rayleigh) damping, s
    edge_damping: float
    friction: float

    @classmethod
    def from_dict(cls, values: dict) -> Material:
        return cls(**{k: float(values[k]) for k in cls.__dataclass_fields__})


@dataclass(frozen=True)
class SimSettings:
    dt: float = 0.004
    fps: float = 25.0
    settle_s: float = 1.0
    solver_iterations: int = 8
    cloth_radius: float = 0.002


def _floats(values: np.ndarray) -> str:
    return " ".join(f"{v:.6g}" for v in np.asarray(values).ravel())


def build_xml(garment: GarmentMesh, vertices: np.ndarray, subject: Subject, pose: dict,
              material: Material, settings: SimSettings) -> str:
    """MJCF of one subject wearing the garment at ``vertices`` (its unstressed shape)."""
    pos, quat = subject.geom_poses(pose)
    bodies = []
    for (name, gtype, _, _, _, size), p, q in zip(subject.geom_table, pos, quat, strict=True):
        kind = {2: "sphere", 3: "capsule", 4: "ellipsoid"}[gtype]
        n = {2: 1, 3: 2, 4: 3}[gtype]
        bodies.append(
            f'<body name="m_{name}" pos="{_floats(p)}" quat="{_floats(q)}" gravcomp="1">'
            f'<freejoint name="j_{name}"/><geom name="{name}" type="{kind}" '
            f'size="{_floats(size[:n])}" mass="50" contype="{BODY_BITS["contype"]}" '
            f'conaffinity="{BODY_BITS["conaffinity"]}" friction="{material.friction} 0.005 0.0001"'
            f'/></body>')
    area = _surface_area(vertices, garment.faces)
    connects = "".join(
        f'<connect body1="cloth_{v}" body2="m_pelvis" anchor="0 0 0" solref="0.01 1"/>'
        for v in garment.attached)
    return f"""<mujoco model="clothreg_garment">
  <option timestep="{settings.dt}" integrator="discrete" solver="CG"
          iterations="{settings.solver_iterations}" tolerance="1e-6" gravity="0 0 -9.81"/>
  <worldbody>
    {''.join(bodies)}
    <flexcomp name="cloth" type="direct" dim="2" radius="{settings.cloth_radius}"
              mass="{material.density * area:.6g}" point="{_floats(vertices)}"
              element="{' '.join(map(str, garment.faces.ravel()))}">
      <contact condim="3" friction="{material.friction}" selfcollide="none"
               contype="{CLOTH_BITS['contype']}" conaffinity="{CLOTH_BITS['conaffinity']}"
               solref="0.008 1" solimp="0.95 0.99 0.0005" margin="0.003"/>
      <edge equality="false" damping="{material.edge_damping}"/>
      <elasticity young="{material.young}" poisson="{material.poisson}"
                  thickness="{material.thickness}" damping="{material.damping}"
                  elastic2d="both"/>
    </flexcomp>
  </worldbody>
  <equality>{connects}</equality>
</mujoco>"""


def _log_warning(message: str) -> None:
    # Into the job's log: MuJoCo's own handler writes MUJOCO_LOG.TXT into the working
    # directory (the repository, for a workflow job).
    print(f"mujoco: warning: {message.strip()}", file=sys.stderr)


def _surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


class ClothSim:
    """One subject's simulation; :meth:`run` yields recorded frames."""

    def __init__(self, garment: GarmentMesh, vertices: np.ndarray, subject: Subject,
                 start_pose: dict, material: Material, settings: SimSettings) -> None:
        import mujoco

        self.mujoco = mujoco
        mujoco.set_mju_user_warning(_log_warning)
        self.subject = subject
        self.settings = settings
        self.model = mujoco.MjModel.from_xml_string(
            build_xml(garment, vertices, subject, start_pose, material, settings))
        self.data = mujoco.MjData(self.model)
        names = [g[0] for g in subject.geom_table]
        joints = [self.model.joint(f"j_{n}") for n in names]
        self.qpos_idx = np.array([j.qposadr[0] + np.arange(7) for j in joints])
        self.qvel_idx = np.array([j.dofadr[0] + np.arange(6) for j in joints])
        self.flex_vert = slice(int(self.model.flex_vertadr[0]),
                               int(self.model.flex_vertadr[0] + self.model.flex_vertnum[0]))
        self.time = 0.0
        self._target = self._body_qpos(start_pose)
        mujoco.mj_forward(self.model, self.data)

    def _body_qpos(self, pose: dict) -> np.ndarray:
        pos, quat = self.subject.geom_poses(pose)
        return np.concatenate([pos, quat], axis=1)  # [G, 7]

    def _drive(self, next_target: np.ndarray) -> None:
        """Put the mannequin at its current target with the velocity that reaches the next."""
        d = self.data
        q1 = np.array(d.qpos)
        q1[self.qpos_idx] = self._target
        q2 = q1.copy()
        q2[self.qpos_idx] = next_target
        vel = np.zeros(self.model.nv)
        self.mujoco.mj_differentiatePos(self.model, vel, self.settings.dt, q1, q2)
        d.qpos[self.qpos_idx.ravel()] = self._target.ravel()
        d.qvel[self.qvel_idx.ravel()] = vel[self.qvel_idx.ravel()]
        self._target = next_target

    def step_pose(self, pose: dict) -> None:
        """Advance one time step, the mannequin reaching ``pose`` at its end."""
        self._drive(self._body_qpos(pose))
        self.mujoco.mj_step(self.model, self.data)
        self.time += self.settings.dt

    def cloth_vertices(self) -> np.ndarray:
        return np.array(self.data.flexvert_xpos[self.flex_vert])

    def body_state(self) -> np.ndarray:
        """[G, 7] pose (pos, quat wxyz) of every mannequin geom now."""
        return self._target.copy()

    def play(self, pose_at: Callable[[float], dict], duration: float,
             record_fps: float | None = None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Step through ``pose_at(t)`` for ``duration`` s; yield (cloth, body) per frame."""
        steps = round(duration / self.settings.dt)
        every = None if record_fps is None else self.settings.dt * record_fps
        recorded = 0
        for k in range(1, steps + 1):
            self.step_pose(pose_at(k * self.settings.dt))
            if every is not None and k * every >= recorded + 1 - 1e-9:
                recorded += 1
                yield self.cloth_vertices(), self.body_state()
