"""Training of the diffusion prior: masked ε-, x0- or v-prediction loss (optionally
min-SNR weighted), AdamW, EMA.

Resumable: every ``checkpoint_every`` steps the whole state (weights, EMA, optimiser,
the random generator, the loss history) is written atomically to one checkpoint that
loads with ``torch.load(weights_only=True)``; a job killed at any point and started
again continues from its last checkpoint and follows the same trajectory as an
uninterrupted run (same seed, same thread count, CPU).
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from clothreg.errors import InputError
from clothreg.io.model_folder import resume, save_checkpoint
from clothreg.prior.model import build_unet, native_bf16
from clothreg.prior.schedule import make_noise_scheduler, snr_loss_weight
from clothreg.prior.settings import PriorSettings


@dataclass
class TrainResult:
    unet: torch.nn.Module  # the raw (non-EMA) network
    ema: object  # diffusers EMAModel
    step: int
    fingerprint: str  # of the settings, seed and data (that of the checkpoints)
    losses: list[float] = field(default_factory=list)
    resumed_from: int | None = None

    def ema_unet(self, settings: PriorSettings, resolution: int) -> torch.nn.Module:
        """A copy of the network holding the EMA weights (what is saved and sampled)."""
        unet = build_unet(settings, resolution).to(next(self.unet.parameters()).device)
        unet.load_state_dict(self.unet.state_dict())
        self.ema.copy_to(unet.parameters())
        return unet.eval()


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
               sample_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared error over the valid UV pixels only (mask [R, R] of 0/1), each sample
    of the batch weighted by ``sample_weight`` [B] (None: 1)."""
    weight = mask.to(pred.dtype).expand_as(pred)
    squared = (pred - target) ** 2 * weight
    if sample_weight is not None:
        squared = squared * sample_weight.to(pred.dtype).view(-1, 1, 1, 1)
    return squared.sum() / weight.sum().clamp(min=1.0)


def training_target(scheduler: object, x0: torch.Tensor, noise: torch.Tensor,
                    t: torch.Tensor, prediction: str) -> torch.Tensor:
    """What the network learns to output: ε, x0, or diffusers' velocity v."""
    if prediction == "v_prediction":
        return scheduler.get_velocity(x0, noise, t)
    return noise if prediction == "epsilon" else x0


def learning_rate(step: int, settings: PriorSettings) -> float:
    """Linear warm-up, then cosine decay to ``lr_min_ratio * lr`` at the last step."""
    if step < settings.lr_warmup:
        return settings.lr * (step + 1) / settings.lr_warmup
    span = max(settings.steps - settings.lr_warmup, 1)
    progress = min((step - settings.lr_warmup) / span, 1.0)
    floor = settings.lr_min_ratio
    return settings.lr * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress)))


def data_fingerprint(maps: np.ndarray) -> list:
    """Shape and a cheap checksum of the training maps (a resume needs the same data)."""
    return [list(maps.shape), float(np.asarray(maps, dtype=np.float64).sum())]


def _amp_dtype(settings: PriorSettings, device: torch.device) -> torch.dtype | None:
    """Mixed precision: on CUDA with ``amp`` (bf16 where supported, else fp16 with a
    scaler); on CPU with ``cpu_bf16`` when the CPU has native bf16 (about 1.6× faster
    training steps of the demo U-Net on an AMX Xeon), fp32 otherwise."""
    if device.type == "cpu":
        if not settings.cpu_bf16:
            return None
        if not native_bf16(device):
            print("prior.cpu_bf16: this CPU has no native bf16; training in fp32",
                  file=sys.stderr)
            return None
        return torch.bfloat16
    if not settings.amp or device.type != "cuda":
        return None
    return torch.bfloat16 if native_bf16(device) else torch.float16


def train(maps: np.ndarray, mask: torch.Tensor, settings: PriorSettings, seed: int,
          checkpoint: str | os.PathLike[str] | None = None, device: str | torch.device = "cpu",
          on_log: Callable[[int, list[float]], None] | None = None,
          progress: bool = True) -> TrainResult:
    """Train (or resume training) the denoiser on normalised UV maps [N, 3, R, R].

    ``mask`` [R, R]: the valid pixels (the loss ignores the others). ``checkpoint``: a
    file path; when it exists with a matching fingerprint (settings, seed, data) the
    run resumes from it, otherwise it starts from step 0. ``on_log(step, losses)`` is
    called every ``log_every`` steps (step counted from 1) and at the end, with the
    losses of the steps since the last call: the host reads the device's losses only
    then, so a GPU step loop never waits on them.
    """
    device = torch.device(device)
    maps = np.asarray(maps)
    if maps.ndim != 4 or maps.shape[1] != 3 or maps.shape[2:] != tuple(mask.shape):
        raise InputError(f"training maps have shape {maps.shape}, expected "
                         f"[N, 3, {mask.shape[0]}, {mask.shape[1]}]")
    if len(maps) == 0:
        raise InputError("no training maps")
    fingerprint = settings.fingerprint(seed, data_fingerprint(maps))
    resolution = maps.shape[-1]

    torch.manual_seed(seed)
    state = _TrainingState.start(settings, resolution, seed, device)
    losses: list[float] = []
    start = 0
    resumed_from = None
    saved = resume(checkpoint, fingerprint, "prior training", device)
    if saved is not None:
        losses = state.restore(saved, device)
        start = resumed_from = int(saved["step"])
    unet, optimizer, ema = state.unet, state.optimizer, state.ema

    data = torch.from_numpy(np.array(maps, dtype=np.float32)).to(device)
    mask_t = mask.to(device=device, dtype=torch.float32)
    scheduler = make_noise_scheduler(settings.train_timesteps, settings.beta_start,
                                     settings.beta_end, prediction=settings.prediction)
    unet.train()
    bar = tqdm(range(start, settings.steps), initial=start, total=settings.steps,
               desc="prior", disable=not progress, mininterval=1.0 if sys.stderr.isatty() else 10.0)
    pending: list[torch.Tensor] = []
    logged = len(losses)

    def read_losses() -> None:
        if pending:
            losses.extend(torch.stack(pending).tolist())
            pending.clear()

    def log(done: int) -> None:
        nonlocal logged
        read_losses()
        bar.set_postfix(loss=f"{losses[-1]:.4f}", refresh=False)
        if on_log is not None:
            on_log(done, losses[logged:])
        logged = len(losses)

    for step in bar:
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(step, settings)
        pending.append(_train_step(unet, optimizer, state.scaler, scheduler, data, mask_t,
                                   settings, state.generator, state.amp_dtype))
        ema.step(unet.parameters())
        done = step + 1
        if done % settings.log_every == 0 or done == settings.steps:
            log(done)
        if checkpoint is not None and (done % settings.checkpoint_every == 0
                                       or done == settings.steps):
            read_losses()
            state.save(checkpoint, fingerprint, done, losses)
    bar.close()
    return TrainResult(unet=unet, ema=ema, step=max(start, settings.steps),
                       fingerprint=fingerprint, losses=losses, resumed_from=resumed_from)


@dataclass
class _TrainingState:
    """What a checkpoint holds besides the step and losses: the network, its optimiser and
    EMA, the fp16 loss scaler and the data-drawing generator."""

    unet: torch.nn.Module
    optimizer: torch.optim.Optimizer
    ema: object
    scaler: object
    generator: torch.Generator
    amp_dtype: torch.dtype | None

    @classmethod
    def start(cls, settings: PriorSettings, resolution: int, seed: int,
              device: torch.device) -> _TrainingState:
        """A fresh network (from the torch seed set before), its optimiser, EMA and scaler,
        and the generator the batches are drawn from."""
        from diffusers.training_utils import EMAModel

        unet = build_unet(settings, resolution).to(device)
        amp_dtype = _amp_dtype(settings, device)
        return cls(unet=unet,
                   optimizer=torch.optim.AdamW(unet.parameters(), lr=settings.lr,
                                               weight_decay=settings.weight_decay),
                   ema=EMAModel(unet.parameters(), decay=settings.ema_decay),
                   scaler=torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16),
                   # Drawn where the data lives (no host-to-device copy per step); its
                   # state is checkpointed, so a resumed run draws what an uninterrupted
                   # one would.
                   generator=torch.Generator(device=device).manual_seed(seed),
                   amp_dtype=amp_dtype)

    def restore(self, saved: dict, device: torch.device) -> list[float]:
        """Load a checkpoint's state; returns its losses."""
        self.unet.load_state_dict(saved["model"])
        self.optimizer.load_state_dict(saved["optimizer"])
        self.ema.load_state_dict(saved["ema"])
        self.ema.to(device)
        self.scaler.load_state_dict(saved["scaler"])
        self.generator.set_state(saved["generator"].cpu())  # a CPU ByteTensor on any device
        torch.set_rng_state(saved["torch_rng"].cpu())
        return saved["losses"].tolist()

    def save(self, path: str | os.PathLike[str], fingerprint: str, step: int,
             losses: list[float]) -> None:
        save_checkpoint(path, fingerprint, step, model=self.unet.state_dict(),
                        ema=self.ema.state_dict(), optimizer=self.optimizer.state_dict(),
                        scaler=self.scaler.state_dict(), generator=self.generator.get_state(),
                        torch_rng=torch.get_rng_state(),
                        losses=torch.tensor(losses, dtype=torch.float64))


def _train_step(unet: torch.nn.Module, optimizer: torch.optim.Optimizer, scaler: object,
                scheduler: object, data: torch.Tensor, mask: torch.Tensor,
                settings: PriorSettings, generator: torch.Generator,
                amp_dtype: torch.dtype | None) -> torch.Tensor:
    """One optimiser step; its loss stays on the device (reading it would sync)."""
    device = data.device
    batch = settings.batch_size
    index = torch.randint(0, len(data), (batch,), generator=generator, device=device)
    t = torch.randint(0, settings.train_timesteps, (batch,), generator=generator,
                      device=device)
    noise = torch.randn((batch, *data.shape[1:]), generator=generator, device=device)
    x0 = data[index]
    x_t = scheduler.add_noise(x0, noise, t)
    target = training_target(scheduler, x0, noise, t, settings.prediction)
    weight = None
    if settings.loss_weighting == "min_snr":
        alphas = scheduler.alphas_cumprod.to(device=device, dtype=torch.float32)[t]
        weight = snr_loss_weight(alphas, settings.prediction, settings.snr_gamma)
    with torch.autocast(device.type, dtype=amp_dtype or torch.float32,
                        enabled=amp_dtype is not None):
        pred = unet(x_t * mask, t).sample
    loss = masked_mse(pred.float(), target, mask, weight)
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    if settings.grad_clip > 0:
        scaler.unscale_(optimizer)
        torch.nn.utils.clip_grad_norm_(unet.parameters(), settings.grad_clip)
    scaler.step(optimizer)
    scaler.update()
    return loss.detach()
