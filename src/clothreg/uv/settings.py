"""The ``uv`` config block: the resolution and bake of the UV displacement maps."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from clothreg.config import Range, Settings

# none: the plain barycentric bake; exact / lsq: its corrections (clothreg.uv.operators);
# smooth: the least-squares correction with a smoothness regulariser (clothreg.uv.smooth);
# auto: chosen from the baked pixels per wedge and the number of wedges.
REFINE_MODES = ("none", "exact", "lsq", "smooth", "auto")
# Read by preview-uv only (its -n), not by the bake: more previews redraw maps.png, not the maps.
PREVIEW_KEYS = ("previews",)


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
    previews: int = 8  # training maps shown in maps.png (preview-uv's -n; the bake's not)
    threads: int = 1
