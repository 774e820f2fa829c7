"""The ``synorim`` config block: its typed settings, keys and defaults.

One source of defaults: the dataclasses below. ``DEFAULTS`` is read off them, and a test
ties them to the schema's defaults. Torch-free, so that building the command line (every
job's start) imports no model code.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from clothreg.errors import InputError


@dataclass
class SynorimConfig:
    """The networks' architecture and the functional map's fit (saved with the model)."""

    n_basis: int = 24
    descriptor_dim: int = 32
    width: int = 32
    layers: int = 3
    k: int = 12
    source_points: int = 512
    target_points: int = 512
    temperature_init: float = 0.05
    temperature_min: float = 0.005
    irls_iterations: int = 3
    huber_k: float = 1.5
    ridge: float = 1e-4
    match_max_dist: float = 0.7
    absolute_positions: bool = True  # False: descriptor/basis nets see positions as offsets
    dilation: int = 1  # > 1: layer l's kNN graph is dilated by dilation**l
    center: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # mm
    scale: float = 1.0  # mm

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "SyNoRiM config") -> SynorimConfig:
        unknown = sorted(set(data) - {f.name for f in fields(cls)})
        if unknown:
            raise InputError(f"{where}: unknown key(s) {unknown}")
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class TrainSettings:
    """Both training stages (descriptors, then bases and refinement)."""

    descriptor_steps: int = 150
    basis_steps: int = 300
    lr: float = 1e-3
    gt_align_prob: float = 0.5
    nce_temperature: float = 0.07
    basis_flow_weight: float = 0.5
    checkpoint_every: int = 100
    augment_deg: float = 0.0
    articulate_prob: float = 0.5
    articulate_bends: int = 1
    articulate_deg: float = 90.0
    articulate_softness: float = 40.0  # mm
    bootstrap_prob: float = 0.5
    seed: int = 0


# The config block's keys: the model's and the training's that a user sets, and inference's.
MODEL_KEYS = ("n_basis", "descriptor_dim", "width", "layers", "k", "source_points",
              "target_points", "irls_iterations", "huber_k", "absolute_positions", "dilation")
TRAIN_KEYS = ("descriptor_steps", "basis_steps", "lr", "gt_align_prob", "checkpoint_every",
              "augment_deg", "articulate_prob", "articulate_bends", "articulate_deg",
              "articulate_softness", "bootstrap_prob")
INFER_DEFAULTS: dict[str, Any] = {"threads": 2, "test_passes": 4, "test_iterations": 3,
                                  "icp_iterations": 30, "icp_trim": 0.9}
INFER_KEYS = tuple(INFER_DEFAULTS)
DEFAULTS: dict[str, Any] = {
    **{key: value for key, value in asdict(SynorimConfig()).items() if key in MODEL_KEYS},
    **{key: value for key, value in asdict(TrainSettings()).items() if key in TRAIN_KEYS},
    **INFER_DEFAULTS,
}
