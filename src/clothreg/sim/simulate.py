"""Stage function: simulate one garment on every subject and clip, write the dataset.

Per subject: dress the sewn garment around the mannequin in the dressing pose, let it
settle while the body moves to the base pose, then play the clips back to back (each
clip starts and ends in the base pose) and record frames at the configured rate. The
template is the settled rest shape on the first subject.
"""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from clothreg.dataset import GarmentData, write_garment
from clothreg.errors import ConfigError
from clothreg.sim.fitting import Dressing, fit_mannequin
from clothreg.sim.mannequin import Subject, envelope_subject, get_subject, signed_distance
from clothreg.sim.motions import (
    BASE_POSE,
    DRESS_POSES,
    blend_poses,
    get_clip,
)
from clothreg.sim.mujoco_sim import ClothSim, Material, SimSettings
from clothreg.sim.patterns import GarmentMesh, make_pattern, sew
from clothreg.sim.settings import TEMPLATE_KINDS, SimulationSettings, kind_of
from clothreg.sim.user_template import load_user_template, tshirt_openings
from clothreg.template import Template

# The cloth of each pattern; `simulation.materials` overrides some of its values.
DEFAULT_MATERIALS = {
    "tshirt1": {"young": 2.0e5, "poisson": 0.3, "thickness": 0.001, "density": 0.16,
                "damping": 0.002, "edge_damping": 0.0, "friction": 0.5},
    "tshirt2": {"young": 6.0e5, "poisson": 0.3, "thickness": 0.0014, "density": 0.22,
                "damping": 0.002, "edge_damping": 0.0, "friction": 0.5},
    "skirt1": {"young": 3.0e5, "poisson": 0.3, "thickness": 0.001, "density": 0.18,
               "damping": 0.002, "edge_damping": 0.0, "friction": 0.4},
    "skirt2": {"young": 3.0e5, "poisson": 0.3, "thickness": 0.001, "density": 0.18,
               "damping": 0.002, "edge_damping": 0.0, "friction": 0.4},
}
@dataclass(eq=False)
class Simulation:
    data: GarmentData
    garment: GarmentMesh
    rest_vertices: np.ndarray  # [V, 3] mm, the unstressed sewn shape (first subject)
    mannequin_poses: np.ndarray  # [F, G, 7] mm + quaternion wxyz
    mannequin_sizes: np.ndarray  # [S, G, 3] mm, per subject in `meta["subjects"]` order
    mannequin_types: np.ndarray  # [G] MuJoCo geom type codes

    def extras(self) -> dict[str, np.ndarray]:
        return {"rest_vertices": self.rest_vertices.astype(np.float32),
                "mannequin_poses": self.mannequin_poses.astype(np.float32),
                "mannequin_sizes": self.mannequin_sizes.astype(np.float32),
                "mannequin_types": self.mannequin_types.astype(np.int32)}


def resolve_settings(settings: SimulationSettings, pattern: str) -> dict:
    """The block resolved for one pattern, checked (pattern, clip and subject names)."""
    cfg = settings.to_dict()
    if pattern not in DEFAULT_MATERIALS:
        raise ConfigError(f"garment pattern {pattern!r} has no sewing pattern; known: "
                          f"{', '.join(DEFAULT_MATERIALS)}")
    kind = kind_of(pattern)
    clips = settings.ordinary_clips(kind)
    rare = settings.clip_of("extrapolation_clip", kind)
    held = settings.clip_of("validation_clip", kind)
    for name in [*clips, *([rare] if rare else []), *([held] if held else [])]:
        get_clip(name)
    for name in cfg["subjects"]:
        get_subject(name)
    material = {**DEFAULT_MATERIALS[pattern], **(cfg["materials"].get(pattern) or {})}
    return {**cfg, "kind": kind, "clip_list": [c for c in clips if c not in (rare, held)],
            "rare_clip": rare, "validation_clip": held, "material": material}


def _anchor_height(subject: Subject, kind: str) -> float:
    return float(subject.rest_joints()["shoulder_l"][2]) if kind == "tshirt" \
        else subject.waist_height()


def _scaled(pose: dict, factor: float) -> dict:
    """A pose whose deviation from the base pose is scaled by ``factor``."""
    keys = set(pose) | set(BASE_POSE)
    zero = (0.0, 0.0, 0.0)
    return {k: tuple(np.asarray(BASE_POSE.get(k, zero)) + factor
                     * (np.asarray(pose.get(k, zero)) - np.asarray(BASE_POSE.get(k, zero))))
            for k in keys}


def simulate(garment_name: str, pattern_name: str, settings: SimulationSettings, seed: int,
             progress: bool = True, template: str | None = None) -> Simulation:
    """Run the whole simulation of one garment (pure: returns arrays, writes nothing).

    The garment is sewn from ``pattern_name``, or with ``template`` (an OBJ with UVs, mm)
    it is that mesh as given, the pattern naming its cloth; the mannequin is fitted into
    it (:mod:`clothreg.sim.fitting`)."""
    from tqdm import tqdm

    cfg = resolve_settings(settings, pattern_name)
    kind = cfg["kind"]
    rng = np.random.default_rng([seed, zlib.crc32(garment_name.encode())])
    envelope = envelope_subject()
    if template is None:
        garment = sew(make_pattern(pattern_name, envelope), int(cfg["resolution"]))
        dressings, fitted = _pattern_dressings(garment, cfg["subjects"], envelope, rng), {}
    else:
        garment, dressings, fitted = _template_dressings(template, kind, cfg["subjects"])
    material = Material.from_dict(cfg["material"])
    physics = SimSettings(dt=float(cfg["dt"]), fps=float(cfg["fps"]),
                          settle_s=float(cfg["settle_s"]),
                          solver_iterations=int(cfg["solver_iterations"]))
    clips = [*cfg["clip_list"], *[c for c in (cfg["validation_clip"], cfg["rare_clip"]) if c]]
    n_frames = int(cfg["frames_per_clip"])
    duration = n_frames / physics.fps
    steps_total = len(cfg["subjects"]) * round(
        (physics.settle_s + len(clips) * duration) / physics.dt)
    bar = tqdm(total=steps_total, desc=f"simulate {garment_name}", unit="step",
               disable=not progress, mininterval=2.0)

    frames, rows, bodies, sizes = [], [], [], []
    template_vertices = rest = None
    for dressing in dressings:
        subject_name = dressing.subject.name
        sim = ClothSim(garment, dressing.vertices, dressing.subject, dressing.pose, material,
                       physics)
        _settle(sim, dressing.pose, physics)
        bar.update(round(physics.settle_s / physics.dt))
        _check_finite(sim.cloth_vertices(), garment_name, subject_name, "settle")
        if template_vertices is None:
            template_vertices, rest = sim.cloth_vertices() * 1000.0, dressing.vertices * 1000.0
        for clip_name in clips:
            factor = 1.0 + cfg["amplitude_jitter"] * rng.uniform(-1.0, 1.0)
            clip_frames, clip_bodies = _record_clip(sim, clip_name, factor, duration, physics)
            frames += clip_frames
            bodies += clip_bodies
            rows += [{"clip": clip_name, "subject": subject_name,
                      "source": f"sim:{clip_name}:{subject_name}",
                      "extrapolation": clip_name == cfg["rare_clip"],
                      "validation": clip_name == cfg["validation_clip"],
                      "clip_frame": k, "time_s": (k + 1) / physics.fps}
                     for k in range(len(clip_frames))]
            bar.update(round(duration / physics.dt))
            _check_finite(np.asarray(clip_frames), garment_name, subject_name, clip_name)
        sizes.append(np.stack([g[5] for g in dressing.subject.geom_table]) * 1000.0)
    bar.close()

    table = pd.DataFrame(rows)
    table.insert(0, "frame", np.arange(len(table)))
    template_out = Template.from_arrays(template_vertices, garment.faces, garment.uvs,
                                        garment.face_uvs)
    meta = {"garment": garment_name, "source": "clothreg.sim mujoco", "pattern": pattern_name,
            "kind": kind, "fps": physics.fps, "dt": physics.dt, "seed": seed,
            "subjects": list(cfg["subjects"]), "clips": clips,
            "extrapolation_clip": cfg["rare_clip"], "validation_clip": cfg["validation_clip"],
            "material": cfg["material"],
            "panels": list(garment.panel_names), "attached_vertices": len(garment.attached),
            "frames_per_clip": n_frames, "axes": "z up, body faces +y", **fitted}
    data = GarmentData(template_out, np.asarray(frames, dtype=np.float32), table, meta)
    return Simulation(data, garment, rest, np.asarray(bodies), np.asarray(sizes),
                      np.array([g[1] for g in envelope.geom_table]))


def _settle(sim: ClothSim, dress_pose: dict, physics: SimSettings) -> None:
    """Hold the dressing pose, then blend it into the base pose, over ``settle_s``."""
    hold = 0.4 * physics.settle_s
    for _ in sim.play(lambda t: blend_poses(
            dress_pose, BASE_POSE, float(np.clip((t - hold) / hold, 0.0, 1.0))),
            physics.settle_s):
        pass


def _record_clip(sim: ClothSim, clip_name: str, factor: float, duration: float,
                 physics: SimSettings) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Play one clip at ``factor`` times its amplitude; returns the cloth and body frames
    (mm) at the recording rate."""
    clip = get_clip(clip_name)
    frames, bodies = [], []
    for cloth, body in sim.play(lambda t: _scaled(clip(t / duration), factor), duration,
                                record_fps=physics.fps):
        frames.append(cloth * 1000.0)
        body_mm = body.copy()
        body_mm[:, :3] *= 1000.0
        bodies.append(body_mm)
    return frames, bodies


def _pattern_dressings(garment: GarmentMesh, subjects: list[str], envelope: Subject,
                       rng: np.random.Generator) -> list[Dressing]:
    """Every subject in the sewn garment, moved up or down to its shoulders (or waist)."""
    # A sub-millimetre jitter breaks the mirror symmetry, so folds differ per seed; it is
    # drawn once: every subject wears the very same garment (same rest lengths).
    sewn = garment.vertices + rng.normal(scale=2e-4, size=garment.vertices.shape)
    pose = DRESS_POSES[garment.kind]
    dressings = []
    for name in subjects:
        subject = get_subject(name)
        start = sewn.copy()
        start[:, 2] += _anchor_height(subject, garment.kind) \
            - _anchor_height(envelope, garment.kind)
        _check_dressing(start, subject, pose, name)
        dressings.append(Dressing(subject, start, pose, float("nan")))
    return dressings


def _template_dressings(path: str, kind: str, subjects: list[str]
                        ) -> tuple[GarmentMesh, list[Dressing], dict]:
    """A user's template as the garment, every subject fitted into it, and the fit (meta:
    the body scale and the 4x4 map of template millimetres to simulation millimetres)."""
    if kind not in TEMPLATE_KINDS:
        raise ConfigError(f"{path}: only T-shirt templates can be simulated (pattern must be a "
                          "T-shirt's, it names the cloth)")
    template = load_user_template(path)
    openings = tshirt_openings(template, path)
    dressings = fit_mannequin(template.vertices, openings, [get_subject(s) for s in subjects],
                              path)
    placement = np.eye(4)  # template mm -> simulation mm (the first subject's frame)
    placement[:3, :3] = openings.rotation
    placement[:3, 3] = dressings[0].vertices[0] * 1000.0 \
        - openings.rotation @ template.vertices[0]
    garment = GarmentMesh(
        vertices=dressings[0].vertices, faces=template.faces, uvs=template.uvs,
        face_uvs=template.face_wedges, face_panel=np.zeros(len(template.faces), dtype=np.int64),
        panel_names=("template",), attached=np.zeros(0, dtype=np.int64), kind=kind)
    fitted = {"template": str(path), "mannequin_scale": dressings[0].subject.height
              / get_subject(subjects[0]).height, "template_placement": placement.tolist()}
    return garment, dressings, fitted


def _check_dressing(vertices: np.ndarray, subject: Subject, pose: dict, name: str) -> None:
    types = np.array([g[1] for g in subject.geom_table])
    sizes = np.stack([g[5] for g in subject.geom_table])
    pos, quat = subject.geom_poses(pose)
    inside = signed_distance(vertices, types, sizes, pos, quat) < 0.0
    if inside.mean() > 0.002:
        raise RuntimeError(f"the sewn garment starts inside {name}'s body at "
                           f"{int(inside.sum())} vertices; the pattern needs more ease")


def _check_finite(vertices: np.ndarray, garment: str, subject: str, where: str) -> None:
    if not np.isfinite(vertices).all():
        raise RuntimeError(f"simulation of {garment} on {subject} diverged during {where}; "
                           "use a smaller simulation.dt")


def write_simulation(out: str | os.PathLike[str], result: Simulation) -> None:
    write_garment(Path(out), result.data, extra=result.extras())
