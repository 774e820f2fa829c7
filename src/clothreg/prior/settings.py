"""Settings of the diffusion prior: the ``prior`` block of the workflow config.

The defaults here are the schema's defaults (workflow/schemas/config.schema.yaml);
``PriorSettings.from_dict`` refuses unknown keys so that a typo never trains silently
with a default.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from clothreg.config import Range, Settings, check_device
from clothreg.errors import ConfigError

PREDICTIONS = ("epsilon", "sample", "v_prediction")  # diffusers' prediction_type names
LOSS_WEIGHTINGS = ("none", "min_snr")
# Read by prior-quality only (its -n), not by the training: more quality samples rerun
# that report, not the prior and every registration after it.
QUALITY_KEYS = ("quality_samples",)
# The schema's `prior` block carries the same bounds (a test compares them).
RANGES = {
    "block_out_channels": Range(minimum=1), "layers_per_block": Range(minimum=1),
    "attention_levels": Range(minimum=0), "attention_head_dim": Range(minimum=1),
    "norm_num_groups": Range(minimum=1), "dropout": Range(minimum=0, maximum=1),
    "train_timesteps": Range(minimum=2), "beta_start": Range(exclusive_minimum=0),
    "beta_end": Range(exclusive_minimum=0, exclusive_maximum=1), "steps": Range(minimum=1),
    "batch_size": Range(minimum=1), "lr": Range(exclusive_minimum=0),
    "lr_warmup": Range(minimum=0), "lr_min_ratio": Range(minimum=0, maximum=1),
    "weight_decay": Range(minimum=0), "grad_clip": Range(minimum=0),
    "ema_decay": Range(minimum=0, exclusive_maximum=1), "checkpoint_every": Range(minimum=1),
    "log_every": Range(minimum=1), "threads": Range(minimum=1),
    "sample_steps": Range(minimum=1), "eta": Range(minimum=0, maximum=1),
    "grid_samples": Range(minimum=1), "quality_samples": Range(minimum=1),
    "snr_gamma": Range(exclusive_minimum=0), "patch_size": Range(minimum=1),
}


@dataclass(frozen=True)
class PriorSettings(Settings):
    BLOCK: ClassVar[str] = "prior"
    RANGES: ClassVar = RANGES
    CHOICES: ClassVar = {"prediction": PREDICTIONS, "loss_weighting": LOSS_WEIGHTINGS}
    # Cadence, sampling and hardware: a resumed job may change them.
    BOOKKEEPING: ClassVar = frozenset({"checkpoint_every", "log_every", "threads", "device",
                                       "sample_steps", "eta", "stitch", "grid_samples",
                                       "quality_samples"})

    # U-Net (diffusers UNet2DModel)
    block_out_channels: tuple[int, ...] = (16, 32, 64, 64)
    layers_per_block: int = 1
    attention_levels: tuple[int, ...] = ()
    mid_attention: bool = False
    attention_head_dim: int = 8
    norm_num_groups: int = 8
    dropout: float = 0.0
    # the network sees the map as patch_size x patch_size pixel blocks stacked as channels
    # (space to depth): patch_size² fewer pixels, so about that much less compute per step
    patch_size: int = 1
    # diffusion
    prediction: str = "epsilon"
    loss_weighting: str = "none"  # "min_snr": Hang et al. 2023, min(SNR, γ) per timestep
    snr_gamma: float = 5.0
    train_timesteps: int = 1000
    beta_start: float = 1e-4
    beta_end: float = 0.02
    # optimisation
    steps: int = 2000
    batch_size: int = 16
    lr: float = 1e-3
    lr_warmup: int = 100
    lr_min_ratio: float = 0.1
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    amp: bool = True
    cpu_bf16: bool = False  # bf16 autocast of training on CPUs with AVX512-BF16 or AMX
    checkpoint_every: int = 200
    log_every: int = 10
    threads: int = 1
    device: str = "auto"
    # sampling and its report
    sample_steps: int = 50
    eta: float = 0.0
    stitch: bool = True
    grid_samples: int = 8
    quality_samples: int = 16

    def check_resolution(self, resolution: int, where: str = "prior") -> None:
        """The UV maps, patched, must halve evenly at every U-Net level."""
        levels = len(self.block_out_channels)
        factor = self.patch_size * 2 ** (levels - 1)
        if resolution % factor:
            raise ConfigError(f"{where}: UV resolution {resolution} is not divisible by "
                              f"{factor} ({levels} U-Net levels, patch size {self.patch_size})")

    def check_values(self, where: str) -> None:
        check_device(self.device, f"{where}.device")
        if self.beta_start >= self.beta_end:
            raise ConfigError(f"prior.beta_start={self.beta_start} must be below "
                              f"beta_end={self.beta_end}")
        if not self.block_out_channels:
            raise ConfigError("prior.block_out_channels must not be empty")
        bad = [c for c in self.block_out_channels if c % self.norm_num_groups]
        if bad:
            raise ConfigError(f"prior.block_out_channels {bad} are not divisible by "
                              f"norm_num_groups={self.norm_num_groups}")
        levels = len(self.block_out_channels)
        if any(not 0 <= i < levels for i in self.attention_levels):
            raise ConfigError(f"prior.attention_levels must index 0..{levels - 1}")
        if not 1 <= self.sample_steps <= self.train_timesteps:
            raise ConfigError("prior.sample_steps must be in [1, train_timesteps]")
