"""The ``baselines`` config block: the refinements of SyNoRiM's result, PCA, the
compositional VAE and 3D-CODED (paper Table 2, supplementary "SyNoRiM refinement").

Torch-free, so that the workflow checks the block when it starts.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar

from clothreg.config import Range, Settings, check_device
from clothreg.errors import ConfigError


@dataclass(frozen=True)
class RefineSettings(Settings):
    """``baselines.refine``: point-to-plane refinement (lap_reg, lap_precond, arap)."""

    BLOCK: ClassVar[str] = "baselines.refine"
    RANGES: ClassVar = {
        "iterations": Range(minimum=0), "lr": Range(exclusive_minimum=0),
        "unit_mm": Range(exclusive_minimum=0), "huber_mm": Range(exclusive_minimum=0),
        "correspondence_every": Range(minimum=1), "scan_points": Range(minimum=0),
        "lambda_lap": Range(minimum=0), "lambda_precond": Range(minimum=0),
        "lambda_arap": Range(minimum=0), "uncovered_lap": Range(minimum=0),
        "uncovered_precond": Range(minimum=0), "uncovered_arap": Range(minimum=0),
    }

    iterations: int = 200
    lr: float = 1e-3
    unit_mm: float = 1000.0  # mm per optimisation unit (1000: metres)
    huber_mm: float = 2.0  # Huber δ of the point-to-plane term (as the registration's)
    correspondence_every: int = 10
    scan_points: int = 8192  # scan points used per frame (a fixed random subset); 0 = all
    lambda_lap: float = 1e3
    lambda_precond: float = 10.0
    lambda_arap: float = 1e-3
    # Each refinement's weight of the registration's pull on the vertices no scan point
    # picks (registration.guidance.uncovered_plane_offsets); 0: the paper's data term.
    uncovered_lap: float = 0.0
    uncovered_precond: float = 0.0
    uncovered_arap: float = 0.0

    def uncovered_weight(self, method: str) -> float:
        """The uncovered-vertex weight of refinement ``method`` (lap_reg, lap_precond, arap)."""
        return {"lap_reg": self.uncovered_lap, "lap_precond": self.uncovered_precond,
                "arap": self.uncovered_arap}[method]


@dataclass(frozen=True)
class PCASettings(Settings):
    """``baselines.pca``: PCA of per-vertex displacements from the mean shape."""

    BLOCK: ClassVar[str] = "baselines.pca"
    RANGES: ClassVar = {"variance": Range(exclusive_minimum=0, maximum=1)}

    variance: float = 0.95  # explained variance the kept components reach


@dataclass(frozen=True)
class VAESettings(Settings):
    """``baselines.vae``: the compositional VAE on the UV displacement maps."""

    BLOCK: ClassVar[str] = "baselines.vae"
    RANGES: ClassVar = {
        "channels": Range(minimum=1), "latent_channels": Range(minimum=1),
        "groups": Range(minimum=1), "steps": Range(minimum=1), "batch_size": Range(minimum=1),
        "lr": Range(exclusive_minimum=0), "kl_weight": Range(minimum=0),
        "checkpoint_every": Range(minimum=1), "log_every": Range(minimum=1),
        "fit_iterations": Range(minimum=0), "fit_lr": Range(exclusive_minimum=0),
        "keypoint_iterations": Range(minimum=0), "huber_mm": Range(exclusive_minimum=0),
        "scan_points": Range(minimum=0), "correspondence_every": Range(minimum=1),
    }

    channels: tuple[int, ...] = (16, 32, 64, 64)  # per encoder level (resolution R/2^(i+1))
    latent_channels: tuple[int, ...] = (8, 4)  # codes at the deepest levels, coarsest first
    groups: int = 8
    steps: int = 600
    batch_size: int = 16
    lr: float = 2e-3
    kl_weight: float = 1e-3
    checkpoint_every: int = 100
    log_every: int = 10
    fit_iterations: int = 100  # test-time Adam iterations on the codes (point-to-plane)
    fit_lr: float = 1e-2
    keypoint_iterations: int = 100  # sparse-keypoint variants: iterations on the keypoints
    huber_mm: float = 2.0
    scan_points: int = 8192
    correspondence_every: int = 10

    def check_values(self, where: str) -> None:
        if not self.channels:
            raise ConfigError(f"{where}.channels: must not be empty")
        if not 1 <= len(self.latent_channels) <= len(self.channels):
            raise ConfigError(f"{where}: 1 <= len(latent_channels) <= len(channels)")
        # each level's GroupNorm takes min(groups, channels) groups
        uneven = [c for c in self.channels if c % min(self.groups, c)]
        if uneven:
            raise ConfigError(f"{where}.channels {uneven} are not divisible by "
                              f"groups={self.groups}")

    def check_resolution(self, resolution: int, where: str = "baselines.vae") -> None:
        """The UV maps must halve evenly at every encoder level."""
        if resolution % (2 ** len(self.channels)):
            raise ConfigError(f"{where}: UV resolution {resolution} is not divisible by "
                              f"2^{len(self.channels)} (one halving per level of channels)")

    def model_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()
                if k in ("channels", "latent_channels", "groups")}


@dataclass(frozen=True)
class CodedSettings(Settings):
    """``baselines.coded``: 3D-CODED's template deformation network and its opt. variant."""

    BLOCK: ClassVar[str] = "baselines.coded"
    RANGES: ClassVar = {
        "latent": Range(minimum=1), "encoder_width": Range(minimum=1),
        "decoder_width": Range(minimum=4), "input_points": Range(minimum=1),
        "decoder_vertices": Range(minimum=1), "steps": Range(minimum=1),
        "batch_size": Range(minimum=1), "lr": Range(exclusive_minimum=0),
        "checkpoint_every": Range(minimum=1), "log_every": Range(minimum=1),
        "opt_iterations": Range(minimum=0), "opt_lr": Range(exclusive_minimum=0),
        "opt_points": Range(minimum=1),
    }

    latent: int = 256
    encoder_width: int = 64
    decoder_width: int = 256
    input_points: int = 1024  # scan points fed to the encoder
    decoder_vertices: int = 2048  # template vertices supervised per step (all if fewer)
    steps: int = 600
    batch_size: int = 8
    lr: float = 1e-3
    checkpoint_every: int = 100
    log_every: int = 10
    opt_iterations: int = 100  # "3D-CODED opt.": Adam iterations on the code (Chamfer)
    opt_lr: float = 5e-3
    opt_points: int = 4096  # scan points of the Chamfer distance

    def model_dict(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items()
                if k in ("latent", "encoder_width", "decoder_width")}


@dataclass(frozen=True)
class BaselinesSettings(Settings):
    """The whole ``baselines`` block."""

    BLOCK: ClassVar[str] = "baselines"
    RANGES: ClassVar = {"threads": Range(minimum=1)}

    threads: int = 1  # the rules' {threads}; a command takes its own --threads
    device: str = "auto"  # of every learned or iterative method (auto: CUDA where there is one)
    refine: RefineSettings = field(default_factory=RefineSettings)
    pca: PCASettings = field(default_factory=PCASettings)
    vae: VAESettings = field(default_factory=VAESettings)
    coded: CodedSettings = field(default_factory=CodedSettings)

    def check_values(self, where: str) -> None:
        check_device(self.device, f"{where}.device")
