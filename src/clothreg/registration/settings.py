"""Settings of one registration variant: the ``registration.variants.<name>`` config block.

Kept free of torch so that the workflow can check every variant when it starts.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any, ClassVar

from clothreg.config import PRECISIONS, Range, Settings, check_device, check_ranges, typed_values
from clothreg.errors import ConfigError
from clothreg.methods import COARSE_METHODS

# The schema's `$defs/registration_variant` carries the same bounds (a test compares them).
RANGES = {
    "keypoints": Range(minimum=0),
    "sample_steps": Range(minimum=1),
    "tau": Range(minimum=0),
    "rho": Range(exclusive_minimum=0),
    "rho_late": Range(minimum=0),
    "max_step_rms": Range(exclusive_minimum=0),
    "final_repeats": Range(minimum=0),
    "final_rho_ratio": Range(exclusive_minimum=0, maximum=1),
    "final_correspondence_every": Range(minimum=1),
    "huber_coarse_mm": Range(exclusive_minimum=0),
    "huber_p2p_mm": Range(exclusive_minimum=0),
    "uncovered_weight": Range(minimum=0),
    "unpicked_anchor_weight": Range(minimum=0),
    "batch_frames": Range(minimum=1),
    "max_points": Range(minimum=100),
    "samples": Range(minimum=1),
}


# Variant keys that choose an input (which prior, which early targets) rather than a
# setting of the sampler: the tune sweep reads the garment's prior and SyNoRiM's targets.
INPUT_KEYS = ("coarse", "prior", "keypoints")


@dataclass(frozen=True)
class RegistrationSettings(Settings):
    """One variant of the method (the ``registration.variants.<name>`` config block)."""

    BLOCK: ClassVar[str] = "variant"
    RANGES: ClassVar = RANGES
    CHOICES: ClassVar = {"precision": PRECISIONS, "coarse": COARSE_METHODS}

    coarse: str = "synorim"  # source of the early-stage targets: a coarse method
    prior: str = "prior"  # the prior: models/<garment>/<prior>/ (a prior_variants entry)
    keypoints: int = 0  # > 0: N_k ground-truth vertices replace the coarse targets
    sample_steps: int = 50  # S
    tau: int = 20  # steps k > tau use the early targets, k <= tau point-to-plane
    rho: float = 0.3  # guidance step size (per-frame normalised, see sampler)
    rho_late: float = 0.0  # step size of the point-to-plane stage and final repeats; 0 = rho
    max_step_rms: float = 0.2  # cap of the guidance update's RMS (noise units)
    final_repeats: int = 5  # repeats of the final denoising step with point-to-plane
    final_rho_ratio: float = 1.0  # their step decays geometrically to rho_late * this
    final_correspondence_every: int = 1  # their nearest-vertex search every n-th repeat
    huber_coarse_mm: float = 10.0
    huber_p2p_mm: float = 2.0
    uncovered_weight: float = 0.0  # pull of the vertices no scan point picks (0: Eq. 7 alone)
    unpicked_anchor_weight: float = 0.0  # their pull to the early targets (0: none)
    batch_frames: int = 4  # frames per network pass
    max_points: int = 8192  # scan points used by point-to-plane guidance (a seeded subset)
    samples: int = 1  # guided samples per frame, each from its own x_T, averaged (1: paper)
    device: str = "auto"
    precision: str = "fp32"  # bf16: the network under bf16 autocast where the device has it
    stitch: bool = True  # Φ∘Ψ after every step; false: the seams' wedges drift apart

    def check_values(self, where: str) -> None:
        if self.tau > self.sample_steps:
            raise ConfigError(f"{where}: tau={self.tau} must lie in [0, "
                              f"sample_steps={self.sample_steps}]")
        check_device(self.device, f"{where}.device")

    def guidance(self) -> Any:
        from clothreg.registration.sampler import GuidanceSettings

        return GuidanceSettings(sample_steps=self.sample_steps, rho=self.rho,
                                rho_late=self.rho_late or self.rho,
                                final_repeats=self.final_repeats,
                                final_rho_ratio=self.final_rho_ratio,
                                max_step_rms=self.max_step_rms, stitch=self.stitch)


@dataclass(frozen=True)
class RegistrationBlock(Settings):
    """The whole ``registration`` block: shards, threads and the named variants."""

    BLOCK: ClassVar[str] = "registration"
    RANGES: ClassVar = {"frames_per_job": Range(minimum=1), "threads": Range(minimum=1)}

    frames_per_job: int = 16  # test frames per registration job (shard)
    threads: int = 1
    defaults: RegistrationSettings = field(default_factory=RegistrationSettings)
    variants: dict[str, dict[str, Any]] = field(default_factory=lambda: {"ours": {}})

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None = None,
                  where: str | None = None) -> RegistrationBlock:
        """The defaults are checked key by key only: a check across keys (tau <=
        sample_steps) applies to each variant, whose own keys may settle it."""
        where = where or cls.BLOCK
        values = dict(values or {})
        shared = typed_values(values.pop("defaults", None) or {}, RegistrationSettings,
                              f"{where}/defaults")
        defaults = replace(RegistrationSettings(), **shared)
        check_ranges(defaults, RANGES, f"{where}/defaults")
        block = cls(defaults=defaults, **typed_values(values, cls, where))
        block.check(where)
        return block

    def check_values(self, where: str) -> None:
        if not isinstance(self.variants, dict) or not all(
                isinstance(v, dict) for v in self.variants.values()):
            raise ConfigError(f"{where}/variants: must map names to settings")
        for name in self.variants:
            self.variant(name, where)

    def variant(self, name: str, where: str | None = None) -> RegistrationSettings:
        """A variant's settings: the defaults, then its own keys."""
        where = where or self.BLOCK
        if name not in self.variants:
            raise ConfigError(f"{where}/variants: no variant {name!r} "
                              f"(has {sorted(self.variants)})")
        return RegistrationSettings.from_dict({**self.defaults.to_dict(), **self.variants[name]},
                                              where=f"{where}/variants/{name}")


@dataclass(frozen=True)
class TuneSettings(Settings):
    """The ``tune`` block: settings swept on the validation frames only."""

    BLOCK: ClassVar[str] = "tune"
    RANGES: ClassVar = {"frames_per_split": Range(minimum=0),
                        "coarse_iterations": Range(minimum=1)}

    in_all: bool = False  # build the tune target with the default target too
    frames_per_split: int = 8  # validation frames per split and garment; 0 = all
    registration: dict[str, list[Any]] = field(
        default_factory=lambda: {"rho": [0.1, 0.3, 1.0], "final_repeats": [0, 5, 10]})
    coarse_iterations: tuple[int, ...] = (1, 2, 3, 4)  # SyNoRiM's test_iterations swept

    def check_values(self, where: str) -> None:
        known = {f.name for f in fields(RegistrationSettings)}
        for key, values in self.registration.items():
            if key not in known:
                raise ConfigError(f"{where}/registration: {key!r} is not a registration "
                                  "setting")
            if key in INPUT_KEYS:
                raise ConfigError(f"{where}/registration/{key}: selects an input, which the "
                                  "sweep does not vary (it reads the garment's prior and "
                                  "SyNoRiM's validation targets)")
            if not isinstance(values, list) or not values:
                raise ConfigError(f"{where}/registration/{key}: must be a non-empty list")
