"""The ``scans`` config block: the synthetic capture's rig, its fusion and its noisy sets.

Pure (no numpy, no renderer), so that the workflow checks the block when it starts.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import ClassVar

from clothreg.config import Range, Settings
from clothreg.errors import ConfigError

# An up axis: auto, or x, y, z with an optional sign (the schema's pattern).
AXIS_PATTERN = re.compile(r"auto|[+-]?[xyz]")
NORMALS = ("image", "knn")
BACKENDS = ("osmesa", "egl")
# Read by the noisy sets (clothreg noise), not by the rendering: a noise level added or
# changed reruns its noisy set, not every garment's scans and the chain after them.
NOISE_KEYS = ("noise",)


def check_axis(name: str, where: str) -> None:
    if not AXIS_PATTERN.fullmatch(name):
        raise ConfigError(f"{where}: {name!r} is not an axis (auto, x, y, z, -x, +y, ...)")


@dataclass(frozen=True)
class RigSettings(Settings):
    """Cameras around the normalised mean shape (``scans.rig``)."""

    BLOCK: ClassVar[str] = "scans.rig"
    RANGES: ClassVar = {
        "side_cameras": Range(minimum=0), "top_cameras": Range(minimum=0, maximum=1),
        "distance_mm": Range(exclusive_minimum=0), "width": Range(minimum=1),
        "height": Range(minimum=1), "fx": Range(exclusive_minimum=0),
        "fy": Range(exclusive_minimum=0),
    }

    side_cameras: int = 6
    top_cameras: int = 1
    distance_mm: float = 1500.0
    elevation_deg: float = 0.0
    azimuth_offset_deg: float = 0.0
    width: int = 256
    height: int = 256
    fx: float = 300.0
    fy: float = 300.0
    up_axis: str = "auto"

    def check_values(self, where: str) -> None:
        check_axis(self.up_axis, f"{where}.up_axis")
        if self.side_cameras + self.top_cameras < 1:
            raise ConfigError(f"{where}: side_cameras + top_cameras must be at least 1")

    def pixels(self) -> int:
        """Every camera's pixels: an upper bound of the points a scan can have."""
        return (self.side_cameras + self.top_cameras) * self.width * self.height


@dataclass(frozen=True)
class NoiseSettings(Settings):
    """The noisy variants of every test set (``scans.noise``), in mm."""

    BLOCK: ClassVar[str] = "scans.noise"
    RANGES: ClassVar = {"gaussian": Range(exclusive_minimum=0),
                        "laplace": Range(exclusive_minimum=0)}

    gaussian: tuple[float, ...] = ()
    laplace: tuple[float, ...] = ()
    reestimate_normals: bool = True

    def check_values(self, where: str) -> None:
        from clothreg.scans.noise import noise_name

        for kind in ("gaussian", "laplace"):
            names = [noise_name(kind, level) for level in getattr(self, kind)]
            twice = sorted({name for name in names if names.count(name) > 1})
            if twice:  # both levels would write the same scan set
                raise ConfigError(f"{where}.{kind}: two levels are both {twice[0]!r}")


@dataclass(frozen=True)
class ScanSettings(Settings):
    """The ``scans`` block."""

    BLOCK: ClassVar[str] = "scans"
    CHOICES: ClassVar = {"backend": BACKENDS, "normals": NORMALS}
    RANGES: ClassVar = {
        "points": Range(minimum=1), "voxel_mm": Range(minimum=0),
        "normal_neighbours": Range(minimum=3), "train_frames": Range(minimum=0),
        "validation_frames": Range(minimum=0), "quality_every": Range(minimum=0),
    }

    backend: str = "osmesa"
    points: int = 24000
    voxel_mm: float = 3.0
    normals: str = "image"
    normal_neighbours: int = 12
    train_frames: int = 200  # 0 = all
    validation_frames: int = 0  # per validation split; 0 = all
    quality_every: int = 10
    up_axis_by_garment: dict[str, str] = field(default_factory=dict)
    rig: RigSettings = field(default_factory=RigSettings)
    noise: NoiseSettings = field(default_factory=NoiseSettings)

    def check_values(self, where: str) -> None:
        if not isinstance(self.up_axis_by_garment, dict):
            raise ConfigError(f"{where}.up_axis_by_garment: must be a mapping")
        for garment, axis in self.up_axis_by_garment.items():
            check_axis(axis, f"{where}.up_axis_by_garment.{garment}")
        if self.points > 2 * self.rig.pixels():  # fusion needs half of them seen
            raise ConfigError(f"{where}.points: {self.points} is more than twice the rig's "
                              f"{self.rig.pixels()} pixels (scans.rig: cameras × width × "
                              "height)")

    def up_axis(self, garment: str | None) -> str:
        """The garment's own up axis where the block names one, else the rig's."""
        return self.up_axis_by_garment.get(garment or "", self.rig.up_axis)
