"""Training SyNoRiM between the mean template and each training frame's scan.

Stage 1 trains the descriptor network alone with an InfoNCE loss on ground-truth
correspondences; stage 2 freezes it and trains the basis and refinement networks (and the
soft-correspondence temperature) end to end through the robust functional map, on the
ground-truth flow of a fresh random subset of template vertices every step (paper, Sec. 4.1).
A share of the stage-2 pairs (``bootstrap_prob``) is restarted from the model's own
registration of it, the starting point of the second and later test iterations
(:class:`clothreg.coarse.infer.SynorimRegistrar`); the networks thus learn to finish a
registration that the first iteration left partway, such as a sleeve raised overhead.

Ground truth: a template vertex's flow is its registered position in the frame minus its
mean position; its corresponding scan point is the scan point nearest to that registered
position, when closer than the scan's own sampling spacing (otherwise it is occluded).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import cached_property

import numpy as np
import torch
from scipy.spatial import cKDTree
from tqdm import tqdm

from clothreg.coarse.augment import articulate, rotation_matrices
from clothreg.coarse.settings import SynorimConfig, TrainSettings
from clothreg.coarse.synorim import Cloud, Synorim, make_cloud
from clothreg.errors import InputError
from clothreg.io.model_folder import (
    fingerprint,
    load_model_folder,
    resume,
    save_checkpoint,
    save_model_folder,
)
from clothreg.io.read import reading
from clothreg.metrics import area_weighted_vertex_normals

MIN_SCAN_POINTS = 100


@dataclass
class TrainingData:
    """Everything a step needs, in mm in the normalised frame."""

    mean: np.ndarray  # [V, 3]
    faces: np.ndarray  # [F, 3] of the template
    gt: np.ndarray  # [S, V, 3] registered vertices of the scanned frames
    points: list[np.ndarray]  # S x [P, 3]
    normals: list[np.ndarray]  # S x [P, 3]
    frames: np.ndarray  # [S] frame indices (for messages)

    @cached_property
    def mean_normals(self) -> np.ndarray:
        return area_weighted_vertex_normals(self.mean, self.faces)


@dataclass
class PairSample:
    source: Cloud
    target: Cloud
    gt_flow: torch.Tensor  # [Ns, 3] normalised units
    corr_source: torch.Tensor  # [K] indices into source
    corr_target: torch.Tensor  # [K] indices into target
    source_index: np.ndarray  # [Ns] template vertices of the source


def check_scan(points: np.ndarray, normals: np.ndarray | None, where: str) -> None:
    """Refuse scans the method cannot register, naming the scan."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{where}: scan points have shape {points.shape}, expected [P, 3]")
    if len(points) < MIN_SCAN_POINTS:
        raise InputError(f"{where}: scan has {len(points)} points; SyNoRiM needs at least "
                         f"{MIN_SCAN_POINTS} (too few to fit {MIN_SCAN_POINTS} matches)")
    if not np.isfinite(points).all():
        raise InputError(f"{where}: scan points contain NaN or inf")
    if normals is not None and np.shape(normals) != points.shape:
        raise InputError(f"{where}: normals have shape {np.shape(normals)}, points "
                         f"{points.shape}")


def default_frame(mean: np.ndarray) -> tuple[list[float], float]:
    """Centre and scale (mm) of the networks' normalised frame, from the mean shape."""
    center = mean.mean(axis=0)
    scale = float(np.linalg.norm(mean - center, axis=1).max())
    return [float(c) for c in center], scale


def random_rotation(max_deg: float, rng: np.random.Generator) -> np.ndarray:
    """A rotation by a uniform angle up to ``max_deg`` about a random axis."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(-max_deg, max_deg))
    return rotation_matrices(axis, np.array([angle]))[0]


def sample_pair(data: TrainingData, index: int, config: SynorimConfig,
                rng: np.random.Generator, settings: TrainSettings | None = None,
                device: torch.device | str = "cpu") -> PairSample:
    """Random template vertices and random scan points of one training frame.

    ``settings.augment_deg`` > 0 rotates the scan and its registered frame together about
    the template's centre (the template stays put); ``settings.articulate_prob`` > 0 bends
    them together (:mod:`clothreg.coarse.augment`), so the networks see parts moved
    farther than the training poses move them, as in the extrapolation poses. The pair's
    tensors are on ``device``; its random draws and ground truth are the same on any.
    """
    settings = TrainSettings() if settings is None else settings
    n_vertices = len(data.mean)
    src = rng.choice(n_vertices, size=min(config.source_points, n_vertices), replace=False)
    points, normals = data.points[index], data.normals[index]
    tgt = rng.choice(len(points), size=min(config.target_points, len(points)), replace=False)
    registered = data.gt[index].astype(np.float64)
    points, normals = points[tgt].astype(np.float64), normals[tgt].astype(np.float64)
    if settings.articulate_prob > 0 and rng.random() < settings.articulate_prob:
        registered, points, normals = articulate(
            data.mean, registered, points, normals, settings.articulate_bends,
            settings.articulate_deg, settings.articulate_softness, rng)
    if settings.augment_deg > 0:
        rot, center = random_rotation(settings.augment_deg, rng), np.asarray(config.center)
        points = (points - center) @ rot.T + center
        normals = normals @ rot.T
        registered = (registered - center) @ rot.T + center
    source = make_cloud(data.mean[src], data.mean_normals[src], config, device)
    target = make_cloud(points, normals, config, device)
    gt_flow = (registered[src] - data.mean[src]) / config.scale
    tree = cKDTree(points)
    spacing = float(tree.query(points, k=2)[0][:, 1].mean())
    dist, nearest = tree.query(registered[src])
    visible = np.flatnonzero(dist < max(spacing, 1e-6))
    return PairSample(source, target, torch.from_numpy(gt_flow.astype(np.float32)).to(device),
                      torch.from_numpy(visible).to(device),
                      torch.from_numpy(nearest[visible]).to(device), src)


def bootstrapped(model: Synorim, pair: PairSample, data: TrainingData) -> PairSample:
    """The pair restarted from the model's own registration of it, as every test
    iteration after the first starts from the previous one's result."""
    with torch.no_grad():
        source = model.encode(pair.source)
        flow = model.flow(source, model.encode(pair.target))["final"]
    config, src = model.config, pair.source_index
    moved = model.targets_mm(source, flow).astype(np.float64)
    # The other template vertices take the displacement of their nearest sampled one:
    # a whole warped mesh, for the normals.
    _, nearest = cKDTree(data.mean[src]).query(data.mean)
    start = data.mean + (moved - data.mean[src])[nearest]
    normals = area_weighted_vertex_normals(start, data.faces)
    return PairSample(make_cloud(moved, normals[src], config, model.device), pair.target,
                      pair.gt_flow - flow, pair.corr_source, pair.corr_target, src)


def descriptor_loss(model: Synorim, pair: PairSample, temperature: float) -> torch.Tensor:
    """InfoNCE: each visible template vertex must pick its scan point among all of them."""
    if len(pair.corr_source) == 0:
        return torch.zeros((), device=model.device, requires_grad=True)
    desc_s = model.describe(pair.source)[pair.corr_source]
    desc_t = model.describe(pair.target)
    logits = desc_s @ desc_t.T / temperature
    return torch.nn.functional.cross_entropy(logits, pair.corr_target)


def flow_loss(model: Synorim, pair: PairSample, use_gt_matches: bool,
              basis_weight: float) -> tuple[torch.Tensor, dict[str, float]]:
    """Mean end-point error of the final flow, plus a bounded term on the basis flow."""
    with torch.no_grad():
        desc_s, desc_t = model.describe(pair.source), model.describe(pair.target)
    source, target = model.encode(pair.source, desc_s), model.encode(pair.target, desc_t)
    matches = None
    if use_gt_matches and len(pair.corr_source) >= 2 * model.config.n_basis:
        matches = (pair.corr_source, pair.corr_target)
    flows = model.flow(source, target, matches)
    err_final = torch.linalg.norm(flows["final"] - pair.gt_flow, dim=-1)
    err_basis = torch.linalg.norm(flows["basis"] - pair.gt_flow, dim=-1)
    # Bounded: a failed map early in training must not dominate the gradient.
    loss = err_final.mean() + basis_weight * err_basis.clamp_max(0.2).mean()
    scale = model.config.scale
    with torch.no_grad():
        err_soft = torch.linalg.norm(flows["soft"] - pair.gt_flow, dim=-1)
        errors = {"epe_final_mm": float(err_final.mean()) * scale,
                  "epe_basis_mm": float(err_basis.mean()) * scale,
                  "epe_soft_mm": float(err_soft.mean()) * scale}
    return loss, errors


def data_fingerprint(data: TrainingData) -> list:
    """The training frames and cheap checksums of their vertices and scans."""
    return [int(f) for f in data.frames] + [float(np.asarray(data.gt).sum()),
                                            float(np.sum([p.sum() for p in data.points]))]


def run_fingerprint(data: TrainingData, config: SynorimConfig, settings: TrainSettings) -> str:
    """What a checkpoint must match to be resumed: settings, architecture and data."""
    return fingerprint(model=config.to_dict(), train=asdict(settings),
                       data=data_fingerprint(data))


def train(data: TrainingData, config: SynorimConfig, settings: TrainSettings,
          checkpoint: str | os.PathLike[str] | None = None,
          callback: Callable[[int, dict[str, float]], None] | None = None,
          progress: bool = True,
          device: torch.device | str = "cpu") -> tuple[Synorim, list[dict[str, float]]]:
    """Both stages; returns the model and one record per step (stage, loss, errors).

    ``checkpoint`` (a file path) receives the state every ``checkpoint_every`` steps and at
    the end of each stage; it is resumed from when it exists with the same settings, seed
    and data (:func:`run_fingerprint`). The model trains on ``device``, initialised on the
    CPU first so that every device starts from the same weights.
    """
    if len(data.points) == 0:
        raise InputError("no training scans: the train set is empty")
    for i, (p, n) in enumerate(zip(data.points, data.normals, strict=True)):
        check_scan(p, n, f"training scan of frame {int(data.frames[i])}")
    torch.manual_seed(settings.seed)
    model = Synorim(config).to(device)
    plan = [("descriptor", settings.descriptor_steps), ("basis", settings.basis_steps)]
    start_stage, start_step = 0, 0
    key = run_fingerprint(data, config, settings)
    saved = resume(checkpoint, key, "SyNoRiM training", device)
    if saved is not None:
        model.load_state_dict(saved["model"])
        start_stage = [name for name, _ in plan].index(saved["stage"])
        start_step = int(saved["step"])
    history: list[dict[str, float]] = []
    global_step = sum(n for _, n in plan[:start_stage]) + start_step
    for stage_index, (stage, steps) in enumerate(plan):
        if stage_index < start_stage or steps == 0:
            continue
        optimizer = torch.optim.Adam(_stage_parameters(model, stage), lr=settings.lr)
        first = start_step if stage_index == start_stage else 0
        if saved is not None and stage_index == start_stage and first > 0:
            optimizer.load_state_dict(saved["optimizer"])
        bar = tqdm(range(first, steps), desc=f"synorim {stage}", disable=not progress,
                   mininterval=2.0)
        for step in bar:
            # Cosine decay as a closed form of the step, so a resumed run matches exactly.
            for group in optimizer.param_groups:
                group["lr"] = settings.lr * 0.5 * (1.0 + math.cos(math.pi * step / steps))
            record = _training_step(model, optimizer, data, config, settings, stage_index,
                                    step)
            history.append(record)
            global_step += 1
            if callback is not None:
                callback(global_step, record)
            bar.set_postfix(loss=f"{record['loss']:.4f}", refresh=False)
            if checkpoint is not None and (step + 1) % settings.checkpoint_every == 0:
                save_checkpoint(checkpoint, key, step + 1, model=model.state_dict(),
                                optimizer=optimizer.state_dict(), stage=stage)
        if checkpoint is not None:
            next_stage = plan[stage_index + 1][0] if stage_index + 1 < len(plan) else stage
            next_step = 0 if stage_index + 1 < len(plan) else steps
            save_checkpoint(checkpoint, key, next_step, model=model.state_dict(),
                            optimizer=optimizer.state_dict(), stage=next_stage)
    return model, history


def _stage_parameters(model: Synorim, stage: str) -> list[torch.nn.Parameter]:
    """What a stage trains: the descriptor net, then the basis and refinement nets."""
    if stage == "descriptor":
        return list(model.descriptor.parameters())
    return [*model.basis.parameters(), *model.refine.parameters(), model.log_temperature]


def _training_step(model: Synorim, optimizer: torch.optim.Optimizer, data: TrainingData,
                   config: SynorimConfig, settings: TrainSettings, stage_index: int,
                   step: int) -> dict[str, float]:
    """One optimiser step of stage ``stage_index`` (0: descriptors, 1: basis); returns
    its record (stage, loss and the flow stage's errors)."""
    # One random stream per step: a resumed run draws exactly the same pairs.
    rng = np.random.default_rng([settings.seed, stage_index, step])
    pair = sample_pair(data, int(rng.integers(len(data.points))), config, rng, settings,
                       model.device)
    if stage_index == 0:
        loss, record = descriptor_loss(model, pair, settings.nce_temperature), {}
    else:
        use_gt = bool(rng.random() < settings.gt_align_prob)
        if rng.random() < settings.bootstrap_prob:
            pair = bootstrapped(model, pair, data)
        loss, record = flow_loss(model, pair, use_gt, settings.basis_flow_weight)
    optimizer.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    optimizer.step()
    return {"stage": float(stage_index), "loss": float(loss.detach()), **record}


def save_model(model: Synorim, folder: str | os.PathLike[str], fingerprint: str,
               training: dict | None = None) -> None:
    """The SyNoRiM model folder: weights, and the architecture and frame in config.json."""
    save_model_folder(folder, "synorim", model.config.to_dict(), model.state_dict(),
                      fingerprint, training)


def load_model(folder: str | os.PathLike[str]) -> Synorim:
    saved = load_model_folder(folder, "synorim")
    with reading(saved.config_path, "SyNoRiM config"):
        config = SynorimConfig.from_dict(saved.config, where=str(saved.config_path))
    return saved.load_into(Synorim(config))


def settings_dict(settings: TrainSettings) -> dict:
    return asdict(settings)
