"""The ``uv`` config block: the resolution and bake of the UV displacement maps."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from clothreg.config import Range, Settings

# none: the plain barycentric bake; exact / lsq: its corrections (clothreg.uv.operators);
# auto: chosen from the baked pixels per wedge.
REFINE_MODES = ("none", "exact", "lsq", "auto")


@dataclass(frozen=True)
class UVSettings(Settings):
    BLOCK: ClassVar[str] = "uv"
    CHOICES: ClassVar = {"refine": REFINE_MODES}
    RANGES: ClassVar = {"resolution": Range(minimum=8), "dilation": Range(minimum=1.5),
                        "previews": Range(minimum=1), "threads": Range(minimum=1)}

    resolution: int = 64  # map size R
    dilation: float = 2.0  # pixels filled beyond the charts
    refine: str = "auto"
    fit_box: bool = False  # stretch the UVs' bounding box to fill the map
    previews: int = 8  # training maps shown in maps.png
    threads: int = 1
