"""The ``synorim`` config block: its typed settings, keys and defaults.

One source of defaults: the dataclasses below (a test ties them to the schema's). The
block is flat in the config; :class:`SynorimSettings` splits it into the model's
architecture, its training and its inference. Torch-free, so that building the command
line (every job's start) imports no model code.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

from clothreg.config import Range, Settings, check_device, typed_values
from clothreg.errors import ConfigError


@dataclass
class SynorimConfig(Settings):
    """The networks' architecture and the functional map's fit (saved with the model)."""

    BLOCK: ClassVar[str] = "SyNoRiM config"
    RANGES: ClassVar = {
        "n_basis": Range(minimum=2), "descriptor_dim": Range(minimum=4),
        "width": Range(minimum=4), "layers": Range(minimum=1), "k": Range(minimum=2),
        "source_points": Range(minimum=64), "target_points": Range(minimum=100),
        "irls_iterations": Range(minimum=0), "huber_k": Range(exclusive_minimum=0),
        "dilation": Range(minimum=1),
    }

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


@dataclass
class TrainSettings(Settings):
    """Both training stages (descriptors, then bases and refinement)."""

    BLOCK: ClassVar[str] = "synorim"
    RANGES: ClassVar = {
        "descriptor_steps": Range(minimum=0), "basis_steps": Range(minimum=0),
        "lr": Range(exclusive_minimum=0), "gt_align_prob": Range(minimum=0, maximum=1),
        "checkpoint_every": Range(minimum=1), "augment_deg": Range(minimum=0),
        "articulate_prob": Range(minimum=0, maximum=1), "articulate_bends": Range(minimum=1),
        "articulate_deg": Range(minimum=0), "articulate_softness": Range(exclusive_minimum=0),
        "bootstrap_prob": Range(minimum=0, maximum=1),
    }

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


@dataclass(frozen=True)
class InferSettings(Settings):
    """Test time: SyNoRiM's passes and refinement iterations, and the ICP baseline's."""

    BLOCK: ClassVar[str] = "synorim"
    RANGES: ClassVar = {
        "test_passes": Range(minimum=1), "test_iterations": Range(minimum=1),
        "icp_iterations": Range(minimum=1), "icp_trim": Range(exclusive_minimum=0, maximum=1),
    }

    test_passes: int = 4
    test_iterations: int = 3
    icp_iterations: int = 30
    icp_trim: float = 0.9


# The keys of the config block: the model's and the training's that a user sets.
MODEL_KEYS = ("n_basis", "descriptor_dim", "width", "layers", "k", "source_points",
              "target_points", "irls_iterations", "huber_k", "absolute_positions", "dilation")
TRAIN_KEYS = ("descriptor_steps", "basis_steps", "lr", "gt_align_prob", "checkpoint_every",
              "augment_deg", "articulate_prob", "articulate_bends", "articulate_deg",
              "articulate_softness", "bootstrap_prob")
INFER_KEYS = tuple(f.name for f in fields(InferSettings))
JOB_KEYS = ("threads", "device")  # where a job runs, not what it computes
# The keys of the block that the simple coarse methods read (SyNoRiM reads them all): a
# change of SyNoRiM's settings reruns neither their targets nor what registers from them.
SIMPLE_METHOD_KEYS = {"mean": (), "icp": ("icp_iterations", "icp_trim")}


@dataclass(frozen=True)
class SynorimSettings(Settings):
    """The whole ``synorim`` block, as the three parts that use it."""

    BLOCK: ClassVar[str] = "synorim"
    RANGES: ClassVar = {"threads": Range(minimum=1)}

    threads: int = 2
    device: str = "auto"  # of training and inference (auto: CUDA where there is one)
    model: SynorimConfig = field(default_factory=SynorimConfig)
    train: TrainSettings = field(default_factory=TrainSettings)
    infer: InferSettings = field(default_factory=InferSettings)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None = None,
                  where: str | None = None) -> SynorimSettings:
        """From the flat block (``{"width": 32, "test_passes": 4, ...}``)."""
        where = where or cls.BLOCK
        values = dict(values or {})
        unknown = sorted(set(values) - set(BLOCK_KEYS))
        if unknown:
            raise ConfigError(f"{where}: unknown keys {unknown}")
        part = {name: {k: values[k] for k in keys if k in values}
                for name, keys in (("model", MODEL_KEYS), ("train", TRAIN_KEYS),
                                   ("infer", INFER_KEYS))}
        jobs = typed_values({k: values[k] for k in JOB_KEYS if k in values}, cls, where)
        settings = cls(**jobs, model=SynorimConfig.from_dict(part["model"], where),
                       train=TrainSettings.from_dict(part["train"], where),
                       infer=InferSettings.from_dict(part["infer"], where))
        settings.check(where)
        return settings

    def check_values(self, where: str) -> None:
        check_device(self.device, f"{where}.device")

    def to_dict(self) -> dict[str, Any]:
        """The flat block, as the config and ``--settings`` give it."""
        model, train = self.model.to_dict(), self.train.to_dict()
        return {"threads": self.threads, "device": self.device, **{k: model[k] for k in MODEL_KEYS},
                **{k: train[k] for k in TRAIN_KEYS}, **self.infer.to_dict()}


BLOCK_KEYS = (*JOB_KEYS, *MODEL_KEYS, *TRAIN_KEYS, *INFER_KEYS)
