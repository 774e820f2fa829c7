"""Registering scans with a prior, in memory: the seeded noise of each frame, the scan
points each frame uses, and batched guided sampling with the multi-stage schedule."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from clothreg.registration.guidance import (
    GuidanceTerm,
    MultiStageSchedule,
    PointToPlane,
    UnpickedTargets,
    VertexTargets,
    WeightedSum,
)
from clothreg.registration.sampler import guided_sample
from clothreg.registration.settings import RegistrationSettings


def frame_noise(shape: tuple[int, ...], frames: np.ndarray, seed: int,
                sample: int = 0) -> torch.Tensor:
    """x_T per frame, seeded by (seed, frame, sample): results do not depend on sharding or
    batching, and sample 0 is the single sample of ``samples: 1``."""
    out = torch.empty((len(frames), *shape))
    for i, frame in enumerate(frames):
        state = (int(seed) * 1_000_003 + int(frame) if sample == 0 else
                 int(np.random.SeedSequence([seed, int(frame), sample]).generate_state(1)[0]))
        out[i] = torch.randn(shape, generator=torch.Generator().manual_seed(state))
    return out


def subsample_scans(points: np.ndarray, normals: np.ndarray, frames: np.ndarray,
                    max_points: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A seeded subset of at most ``max_points`` scan points per frame (fixed per frame)."""
    if points.shape[1] <= max_points:
        return points, normals
    rows = [np.sort(np.random.default_rng([seed, int(f)]).choice(points.shape[1], max_points,
                                                                 replace=False))
            for f in frames]
    return (np.stack([p[r] for p, r in zip(points, rows, strict=True)]),
            np.stack([n[r] for n, r in zip(normals, rows, strict=True)]))


def schedule(batch: list[torch.Tensor], settings: RegistrationSettings,
             indices: torch.Tensor | None, targets_throughout: bool) -> MultiStageSchedule:
    """The guidance of one batch of (points, normals, early targets); fresh per sample,
    since the final term caches its correspondences."""
    points, normals, targets = batch
    early: GuidanceTerm = VertexTargets(targets, settings.huber_coarse_mm, indices)
    if targets_throughout:
        return MultiStageSchedule(early=early, late=early, tau=0, final=early)
    late = PointToPlane(points, normals, delta=settings.huber_p2p_mm,
                        uncovered_weight=settings.uncovered_weight)
    final = PointToPlane(points, normals, delta=settings.huber_p2p_mm,
                         correspondence_every=settings.final_correspondence_every,
                         uncovered_weight=settings.uncovered_weight)
    if settings.unpicked_anchor_weight > 0:
        late, final = (WeightedSum([term, UnpickedTargets(early, term)],
                                   [1.0, settings.unpicked_anchor_weight])
                       for term in (late, final))
    return MultiStageSchedule(early=early, late=late, tau=settings.tau, final=final)


def register_frames(prior: Any, frames: np.ndarray, points: np.ndarray, normals: np.ndarray,
                    early_targets: np.ndarray, settings: RegistrationSettings, seed: int,
                    target_indices: np.ndarray | None = None, progress: bool = True,
                    targets_throughout: bool = False,
                    on_maps: Callable[[torch.Tensor], Any] | None = None,
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Register a batch of scans; returns vertices [N, V, 3] (mm, normalised) and seconds [N].

    ``early_targets`` [N, K, 3] are target positions of all template vertices (K = V) or
    of ``target_indices`` (sparse keypoints). ``targets_throughout``: the targets guide
    every step, the final repeats too, and the scans none (the prior floor: how close
    the sampler gets to known vertex positions). ``settings.samples`` > 1 averages that
    many guided samples per frame. ``on_maps`` sees each batch's x0 maps [B, C, R, R]
    (the samples' mean) before Ψ merges the seams' wedges.
    """
    prior = prior.with_precision(settings.precision)
    device = next(prior.unet.parameters()).device
    shape = prior.map_shape
    points, normals = subsample_scans(np.asarray(points), np.asarray(normals), frames,
                                      settings.max_points, seed)
    noise = [frame_noise(shape, frames, seed, k) for k in range(settings.samples)]
    indices = None if target_indices is None else torch.as_tensor(target_indices, device=device)
    vertices, seconds = [], []
    batches = range(0, len(frames), settings.batch_frames)
    for start in tqdm(batches, desc="register", unit="batch", disable=not progress):
        stop = min(start + settings.batch_frames, len(frames))
        batch = [torch.as_tensor(np.asarray(a[start:stop]), dtype=torch.float32, device=device)
                 for a in (points, normals, early_targets)]
        begin = time.perf_counter()
        # The vertex-wise mean of the samples (Ψ is affine: the mean of their maps).
        x0 = torch.stack([guided_sample(prior, schedule(batch, settings, indices,
                                                        targets_throughout),
                                        x_T[start:stop].to(device), settings.guidance())
                          for x_T in noise]).mean(0)
        with torch.no_grad():
            vertices.append(prior.layout.to_vertices(x0).cpu().numpy())
        if on_maps is not None:
            on_maps(x0)
        seconds += [(time.perf_counter() - begin) / (stop - start)] * (stop - start)
    return np.concatenate(vertices).astype(np.float32), np.asarray(seconds)
