"""Motion clips: smooth joint trajectories of the mannequin, sampled at a fixed frame rate.

A clip maps its phase ``u`` in [0, 1] to a pose (see :mod:`clothreg.sim.mannequin`).
Every clip starts and ends in the base pose (arms lowered, "A-pose") at rest, with a
``sin²`` window, so clips can be played back to back without a jump. The rare clips
(``arms_crossed_overhead`` for T-shirts, ``high_kick`` for skirts) reach poses no
ordinary clip comes near: they are the extrapolation test sets. A second rare clip per
kind (``arms_diagonal_overhead``, ``high_knee``) is the extrapolation validation set.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from clothreg.errors import ConfigError

BASE_POSE: dict = {"shoulder_l": (0.0, 55.0, 0.0), "shoulder_r": (0.0, 55.0, 0.0),
                   "elbow_l": (0.0, 0.0, 10.0), "elbow_r": (0.0, 0.0, 10.0)}
# The T-shirt is dressed with the arms spread (its sleeves are cut along ±x).
DRESS_POSES: dict[str, dict] = {"tshirt": {}, "skirt": BASE_POSE}


def _window(u: float) -> float:
    return float(np.sin(np.pi * np.clip(u, 0.0, 1.0)) ** 2)


def _wave(u: float, cycles: float, phase: float = 0.0) -> float:
    return float(np.sin(2.0 * np.pi * (cycles * u + phase)))


def _add(pose: dict, joint: str, delta: Sequence[float]) -> None:
    base = np.asarray(pose.get(joint, (0.0, 0.0, 0.0)), dtype=np.float64)
    pose[joint] = tuple(base + np.asarray(delta, dtype=np.float64))


def _pose(**deltas) -> dict:
    pose = {k: tuple(v) for k, v in BASE_POSE.items()}
    for joint, delta in deltas.items():
        if joint == "root_pos":
            pose["root_pos"] = tuple(delta)
        else:
            _add(pose, joint, delta)
    return pose


def arm_swing(u: float) -> dict:
    w, s = _window(u), _wave(u, 2.0)
    return _pose(shoulder_l=(40 * w * s, -10 * w, 0), shoulder_r=(-40 * w * s, -10 * w, 0),
                 elbow_l=(0, 0, 25 * w), elbow_r=(0, 0, 25 * w), spine=(0, 0, 8 * w * s))


def arm_raise(u: float) -> dict:
    w = _window(u)
    side = 0.5 + 0.5 * _wave(u, 1.0, -0.25)  # left arm first, right later
    return _pose(shoulder_l=(10 * w, -80 * w * side, 0),
                 shoulder_r=(10 * w, -80 * w * (1 - side) - 20 * w, 0),
                 elbow_l=(0, 0, 20 * w), chest=(0, 6 * w * (side - 0.5), 0))


def torso_twist(u: float) -> dict:
    w, s = _window(u), _wave(u, 1.5)
    return _pose(spine=(0, 0, 30 * w * s), chest=(0, 0, 18 * w * s),
                 shoulder_l=(15 * w * s, -20 * w, 0), shoulder_r=(-15 * w * s, -20 * w, 0),
                 elbow_l=(0, 0, 30 * w), elbow_r=(0, 0, 30 * w))


def torso_bend(u: float) -> dict:
    w = _window(u)
    side = _wave(u, 1.0)
    return _pose(spine=(-30 * w, 14 * w * side, 0), chest=(-15 * w, 8 * w * side, 0),
                 shoulder_l=(35 * w, 0, 0), shoulder_r=(35 * w, 0, 0),
                 hip_l=(12 * w, 0, 0), hip_r=(12 * w, 0, 0))


def reach(u: float) -> dict:
    w = _window(u)
    left = _window(2 * u)
    right = _window(2 * u - 1)
    return _pose(shoulder_l=(85 * left, -25 * left, 0), shoulder_r=(85 * right, -25 * right, 0),
                 elbow_l=(0, 0, -8 * left), elbow_r=(0, 0, -8 * right),
                 chest=(-8 * w, 0, 20 * (right - left)), spine=(-6 * w, 0, 10 * (right - left)))


def walk(u: float) -> dict:
    w, s = _window(u), _wave(u, 2.0)
    c = _wave(u, 2.0, 0.25)
    return _pose(hip_l=(28 * w * s, 0, 0), hip_r=(-28 * w * s, 0, 0),
                 knee_l=(-35 * w * max(c, 0.0), 0, 0), knee_r=(-35 * w * max(-c, 0.0), 0, 0),
                 shoulder_l=(-25 * w * s, 0, 0), shoulder_r=(25 * w * s, 0, 0),
                 elbow_l=(0, 0, 20 * w), elbow_r=(0, 0, 20 * w),
                 spine=(0, 0, 6 * w * s), root_pos=(0.0, 0.0, 0.012 * w * abs(c)))


def squat(u: float) -> dict:
    w = _window(u)
    return _pose(hip_l=(75 * w, -8 * w, 0), hip_r=(75 * w, -8 * w, 0),
                 knee_l=(-100 * w, 0, 0), knee_r=(-100 * w, 0, 0),
                 ankle_l=(30 * w, 0, 0), ankle_r=(30 * w, 0, 0), spine=(-22 * w, 0, 0),
                 shoulder_l=(60 * w, -15 * w, 0), shoulder_r=(60 * w, -15 * w, 0),
                 root_pos=(0.0, -0.06 * w, -0.27 * w))


def kick(u: float) -> dict:
    left = _window(2 * u)
    right = _window(2 * u - 1)
    return _pose(hip_l=(45 * left, -6 * left, 0), hip_r=(45 * right, -6 * right, 0),
                 knee_l=(-30 * left, 0, 0), knee_r=(-30 * right, 0, 0),
                 shoulder_l=(0, -25 * (left + right), 0), shoulder_r=(0, -25 * (left + right), 0),
                 spine=(-6 * (left + right), 0, 0))


def arms_crossed_overhead(u: float) -> dict:
    """Rare: both arms raised past vertical and crossed over the head, torso leaning back."""
    w = _window(u)
    return _pose(shoulder_l=(12 * w, -170 * w, 0), shoulder_r=(18 * w, -172 * w, 0),
                 elbow_l=(0, 0, 35 * w), elbow_r=(0, 0, 35 * w), spine=(10 * w, 0, 0),
                 chest=(8 * w, 0, 0))


def high_kick(u: float) -> dict:
    """Rare: one straight-leg kick to hip height with the torso leaning back."""
    w = _window(u)
    return _pose(hip_l=(95 * w, -10 * w, 0), hip_r=(-8 * w, 6 * w, 0), knee_l=(-5 * w, 0, 0),
                 spine=(16 * w, 0, 0), shoulder_l=(0, -40 * w, 0), shoulder_r=(0, -40 * w, 0),
                 root_pos=(0.0, -0.05 * w, 0.0))


def arms_diagonal_overhead(u: float) -> dict:
    """Rare, for validation only: the arms raised forward-sideways past the head, one after
    the other, the chest turning with them (not crossed, unlike the test clip)."""
    w = _window(u)
    left, right = _window(1.6 * u), _window(1.6 * u - 0.6)
    return _pose(shoulder_l=(95 * left, -120 * left, 0), shoulder_r=(95 * right, -120 * right, 0),
                 elbow_l=(0, 0, 25 * left), elbow_r=(0, 0, 25 * right),
                 chest=(0, 0, 15 * (left - right)), spine=(-6 * w, 0, 0))


def high_knee(u: float) -> dict:
    """Rare, for validation only: the right knee pulled up to the chest, the torso leaning
    forward over it (a bent leg, unlike the test clip's straight kick)."""
    w = _window(u)
    return _pose(hip_r=(105 * w, 8 * w, 0), knee_r=(-115 * w, 0, 0), hip_l=(-6 * w, 0, 0),
                 spine=(-14 * w, 0, 0), shoulder_l=(20 * w, -30 * w, 0),
                 shoulder_r=(-10 * w, -30 * w, 0), root_pos=(0.0, -0.03 * w, 0.0))


CLIPS: dict[str, Callable[[float], dict]] = {f.__name__: f for f in (
    arm_swing, arm_raise, torso_twist, torso_bend, reach, walk, squat, kick,
    arms_crossed_overhead, high_kick, arms_diagonal_overhead, high_knee)}
RARE_CLIPS = {"tshirt": "arms_crossed_overhead", "skirt": "high_kick"}
# A second rare motion per kind, simulated like the rare test clip, for validation only.
VALIDATION_CLIPS = {"tshirt": "arms_diagonal_overhead", "skirt": "high_knee"}
ORDINARY_CLIPS = tuple(c for c in CLIPS
                       if c not in {*RARE_CLIPS.values(), *VALIDATION_CLIPS.values()})


def get_clip(name: str) -> Callable[[float], dict]:
    if name not in CLIPS:
        raise ConfigError(f"unknown motion clip {name!r}; known clips: {', '.join(CLIPS)}")
    return CLIPS[name]


def blend_poses(a: dict, b: dict, t: float) -> dict:
    """Joint-angle blend of two poses (``t`` = 0 gives ``a``), smoothstepped."""
    s = t * t * (3.0 - 2.0 * t)
    keys = set(a) | set(b)
    return {k: tuple((1 - s) * np.asarray(a.get(k, (0.0, 0.0, 0.0)))
                     + s * np.asarray(b.get(k, (0.0, 0.0, 0.0)))) for k in keys}
