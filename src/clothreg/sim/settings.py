"""The ``simulation`` config block: the embedded dataset's subjects, clips and physics."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from clothreg.config import Range, Settings
from clothreg.errors import ConfigError
from clothreg.sim.motions import ORDINARY_CLIPS, RARE_CLIPS, VALIDATION_CLIPS

KINDS = ("tshirt", "skirt")
PATTERNS = ("tshirt1", "tshirt2", "skirt1", "skirt2")
DEFAULT_PATTERN = "tshirt1"  # the cloth of a user template given without a pattern
# The cloth's parameters a config may override (clothreg.sim.mujoco_sim.Material).
MATERIAL_KEYS = ("young", "poisson", "thickness", "density", "damping", "edge_damping",
                 "friction")


# The garment kinds whose user template can be simulated (openings fitted to a mannequin).
TEMPLATE_KINDS = ("tshirt",)


def kind_of(pattern: str) -> str:
    """The garment kind of a sewing pattern: which clips and rare motions it gets."""
    return "skirt" if pattern.startswith("skirt") else "tshirt"


def _clips_problem(clips: Any) -> str | None:
    """Why ``clips`` is not null, a list of names or {kind: list of names}, if it is not."""
    if clips is None:
        return None
    lists = clips.values() if isinstance(clips, Mapping) else [clips]
    if isinstance(clips, Mapping) and set(clips) - set(KINDS):
        return f"keys must be among {list(KINDS)}"
    if not all(isinstance(names, list | tuple) and names
               and all(isinstance(n, str) for n in names) for names in lists):
        return "must be null, a list of clip names or {tshirt: [...], skirt: [...]}"
    return None


def _per_kind(values: Mapping[str, Any], where: str) -> None:
    unknown = sorted(set(values) - set(KINDS))
    if unknown:
        raise ConfigError(f"{where}: unknown garment kinds {unknown} (known: {list(KINDS)})")


def _check_material(pattern: str, material: Any, where: str) -> None:
    if pattern not in PATTERNS:
        raise ConfigError(f"{where}: not a sewing pattern (known: {list(PATTERNS)})")
    if not isinstance(material, Mapping):
        raise ConfigError(f"{where}: must be a mapping of material parameters")
    unknown = sorted(set(material) - set(MATERIAL_KEYS))
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown} (known: {list(MATERIAL_KEYS)})")
    for key, value in material.items():
        if isinstance(value, bool) or not isinstance(value, int | float) or value < 0:
            raise ConfigError(f"{where}.{key}: {value!r} is not a non-negative number")


@dataclass(frozen=True)
class SimulationSettings(Settings):
    """The ``simulation`` block (clip and subject names are checked against the clip and
    mannequin libraries when a garment is simulated)."""

    BLOCK: ClassVar[str] = "simulation"
    RANGES: ClassVar = {
        "resolution": Range(minimum=100), "frames_per_clip": Range(minimum=2),
        "fps": Range(exclusive_minimum=0), "dt": Range(exclusive_minimum=0, maximum=0.01),
        "settle_s": Range(minimum=0.1), "solver_iterations": Range(minimum=1),
        "amplitude_jitter": Range(minimum=0, maximum=0.5),
        "threads": Range(minimum=1, maximum=1),
    }

    resolution: int = 1600
    subjects: tuple[str, ...] = ("subject_00",)
    clips: Any = None  # null = every ordinary clip; a list; or {kind: list}
    extrapolation_clip: dict[str, str | None] = field(
        default_factory=lambda: dict(RARE_CLIPS))
    validation_clip: dict[str, str | None] = field(
        default_factory=lambda: dict(VALIDATION_CLIPS))
    frames_per_clip: int = 40
    fps: float = 25.0
    dt: float = 0.004
    settle_s: float = 1.0
    solver_iterations: int = 8
    amplitude_jitter: float = 0.1
    threads: int = 1
    materials: dict[str, dict[str, float]] = field(default_factory=dict)

    def check_values(self, where: str) -> None:
        if not self.subjects:
            raise ConfigError(f"{where}.subjects: is empty")
        problem = _clips_problem(self.clips)
        if problem:
            raise ConfigError(f"{where}.clips: {problem}")
        for key in ("extrapolation_clip", "validation_clip", "materials"):
            value = getattr(self, key)
            if not isinstance(value, Mapping):
                raise ConfigError(f"{where}.{key}: must be a mapping, got {value!r}")
        _per_kind(self.extrapolation_clip, f"{where}.extrapolation_clip")
        _per_kind(self.validation_clip, f"{where}.validation_clip")
        for kind in RARE_CLIPS:
            rare = self.clip_of("extrapolation_clip", kind)
            if rare and self.clip_of("validation_clip", kind) == rare:
                raise ConfigError(f"{where}.validation_clip: the {kind} validation clip must "
                                  f"differ from its extrapolation clip {rare!r}")
        if self.fps * self.dt > 1:  # one frame at most per physics step
            raise ConfigError(f"{where}.fps: {self.fps:g} frames a second is more than one "
                              f"per physics step (dt={self.dt:g} s): fps × dt must be <= 1")
        for pattern, material in self.materials.items():
            _check_material(pattern, material, f"{where}.materials.{pattern}")

    def ordinary_clips(self, kind: str) -> list[str]:
        """The clips a garment of ``kind`` is trained and interpolated on, as configured."""
        clips = self.clips.get(kind) if isinstance(self.clips, Mapping) else self.clips
        return list(clips) if clips is not None else list(ORDINARY_CLIPS)

    def simulated_clips(self, kind: str) -> set[str]:
        """Every clip a garment of ``kind`` is simulated in (its frames table's clips)."""
        rare_and_held = (self.clip_of(key, kind) for key in ("extrapolation_clip",
                                                             "validation_clip"))
        return {*self.ordinary_clips(kind), *(clip for clip in rare_and_held if clip)}

    def clip_of(self, key: str, kind: str) -> str | None:
        """The rare (``extrapolation_clip``) or held-out (``validation_clip``) clip of a
        garment kind; a block that names one kind keeps the other's default."""
        defaults = {"extrapolation_clip": RARE_CLIPS, "validation_clip": VALIDATION_CLIPS}
        return {**defaults[key], **getattr(self, key)}[kind]
