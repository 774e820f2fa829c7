"""Registration stages: test-frame shards for the workflow, and a user's single scan.

Targets for the early stage come from a coarse registration (``coarse/<method>/``) or
from N_k ground-truth keypoints (the application experiment); the sampler only sees
guidance terms.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from clothreg.atomic import atomic_dir, save_npz
from clothreg.errors import ConfigError, InputError
from clothreg.io.read import load_npy, load_npz, read_parquet, reading
from clothreg.prior.model import resolve_device
from clothreg.registration.guidance import (
    GuidanceTerm,
    MultiStageSchedule,
    PointToPlane,
    VertexTargets,
)
from clothreg.registration.sampler import guided_sample
from clothreg.registration.settings import RegistrationSettings
from clothreg.splits import TEST_SPLITS


def frame_noise(shape: tuple[int, ...], frames: np.ndarray, seed: int) -> torch.Tensor:
    """x_T per frame, seeded by (seed, frame): results do not depend on sharding or batching."""
    out = torch.empty((len(frames), *shape))
    for i, frame in enumerate(frames):
        generator = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(frame))
        out[i] = torch.randn(shape, generator=generator)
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


def register_frames(prior: Any, frames: np.ndarray, points: np.ndarray, normals: np.ndarray,
                    early_targets: np.ndarray, settings: RegistrationSettings, seed: int,
                    target_indices: np.ndarray | None = None, progress: bool = True,
                    targets_throughout: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Register a batch of scans; returns vertices [N, V, 3] (mm, normalised) and seconds [N].

    ``early_targets`` [N, K, 3] are target positions of all template vertices (K = V) or
    of ``target_indices`` (sparse keypoints). ``targets_throughout``: the targets guide
    every step, the final repeats too, and the scans none (the prior floor: how close
    the sampler gets to known vertex positions).
    """
    prior = prior.with_precision(settings.precision)
    device = next(prior.unet.parameters()).device
    shape = (prior.unet.config.in_channels, prior.resolution, prior.resolution)
    points, normals = subsample_scans(np.asarray(points), np.asarray(normals), frames,
                                      settings.max_points, seed)
    noise = frame_noise(shape, frames, seed)
    indices = None if target_indices is None else torch.as_tensor(target_indices, device=device)
    vertices, seconds = [], []
    batches = range(0, len(frames), settings.batch_frames)
    for start in tqdm(batches, desc="register", unit="batch", disable=not progress):
        stop = min(start + settings.batch_frames, len(frames))
        batch = [torch.as_tensor(np.asarray(a[start:stop]), dtype=torch.float32, device=device)
                 for a in (points, normals, early_targets)]
        early: GuidanceTerm = VertexTargets(batch[2], settings.huber_coarse_mm, indices)
        if targets_throughout:
            schedule = MultiStageSchedule(early=early, late=early, tau=0, final=early)
        else:
            late = PointToPlane(batch[0], batch[1], delta=settings.huber_p2p_mm)
            final = PointToPlane(batch[0], batch[1], delta=settings.huber_p2p_mm,
                                 correspondence_every=settings.final_correspondence_every)
            schedule = MultiStageSchedule(early=early, late=late, tau=settings.tau, final=final)
        begin = time.perf_counter()
        x0 = guided_sample(prior, schedule, noise[start:stop].to(device), settings.guidance())
        with torch.no_grad():
            vertices.append(prior.layout.to_vertices(x0).cpu().numpy())
        seconds += [(time.perf_counter() - begin) / (stop - start)] * (stop - start)
    return np.concatenate(vertices).astype(np.float32), np.asarray(seconds)


def test_frames(split_table: pd.DataFrame) -> pd.DataFrame:
    """The test frames (interpolation then extrapolation), in a fixed order for sharding."""
    rows = split_table[split_table["split"].isin(TEST_SPLITS)]
    return rows.sort_values(["frame"]).reset_index(drop=True)


def shard_count(split_table: pd.DataFrame, frames_per_job: int) -> int:
    return max(1, math.ceil(len(test_frames(split_table)) / frames_per_job))


def shard_frames(split_table: pd.DataFrame, shard: int, frames_per_job: int) -> np.ndarray:
    frames = test_frames(split_table)["frame"].to_numpy()
    return frames[shard * frames_per_job:(shard + 1) * frames_per_job]


def keypoint_indices(n_vertices: int, count: int, seed: int) -> np.ndarray:
    """The N_k tracked vertices: a fixed random subset, the same for every frame."""
    if count > n_vertices:
        raise ConfigError(f"registration: {count} keypoints but the template has {n_vertices} "
                          "vertices")
    return np.sort(np.random.default_rng(seed).choice(n_vertices, count, replace=False))


def load_coarse(path: str | os.PathLike[str], frames: np.ndarray) -> np.ndarray:
    """Coarse targets [N, V, 3] of the given frames from ``coarse/<method>/<garment>/test.npz``."""
    data = load_npz(path, "coarse targets")
    with reading(path, "coarse targets"):
        stored = {int(f): i for i, f in enumerate(data["frames"])}
        missing = [int(f) for f in frames if int(f) not in stored]
        if missing:
            raise InputError(f"{path}: no coarse targets for frame {missing[0]}")
        return data["targets"][[stored[int(f)] for f in frames]]


def write_meshes(folder: str | os.PathLike[str], frames: np.ndarray, vertices: np.ndarray,
                 faces: np.ndarray, rotations: np.ndarray, translations: np.ndarray,
                 overwrite: bool = False) -> None:
    """PLY meshes in the template's topology, normalised and in world coordinates."""
    import trimesh

    from clothreg.procrustes import apply_rigid

    with atomic_dir(folder, overwrite=overwrite) as tmp:
        for frame, verts in zip(frames, vertices, strict=True):
            world = apply_rigid(verts.astype(np.float64), rotations[frame], translations[frame])
            for name, points in (("normalized", verts), ("world", world)):
                trimesh.Trimesh(points, faces, process=False).export(
                    tmp / f"frame_{int(frame):06d}_{name}.ply")


def register_shard_stage(prior_dir: str | os.PathLike[str], scans_path: str | os.PathLike[str],
                         split_path: str | os.PathLike[str],
                         normalized_dir: str | os.PathLike[str], shard: int,
                         frames_per_job: int, settings: RegistrationSettings, seed: int,
                         out: str | os.PathLike[str], mesh_dir: str | os.PathLike[str],
                         coarse_path: str | os.PathLike[str] | None = None,
                         overwrite: bool = False) -> dict[str, Any]:
    """Stage: register one shard of a garment's test frames; writes npz + PLY meshes."""
    from clothreg.dataset import load_garment
    from clothreg.prior.model import load_prior
    from clothreg.procrustes import load_transforms
    from clothreg.scans import load_scans

    frames = shard_frames(read_parquet(split_path, "split table"), shard, frames_per_job)
    truth = load_garment(normalized_dir)
    scans = load_scans(scans_path)
    rows = [scans.row(f) for f in frames]
    indices = None
    if settings.keypoints > 0:
        indices = keypoint_indices(truth.template.n_vertices, settings.keypoints, seed)
        early = np.asarray(truth.vertices[frames][:, indices])
    else:
        if coarse_path is None:
            raise ConfigError("registration: a coarse method's targets are needed")
        early = load_coarse(coarse_path, frames)
    prior = load_prior(prior_dir, device=resolve_device(settings.device)).requires_grad_(False)
    vertices, seconds = register_frames(prior, frames, scans.points[rows], scans.normals[rows],
                                        early, settings, seed, indices)
    rotations, translations = load_transforms(normalized_dir)
    write_meshes(mesh_dir, frames, vertices, truth.template.faces, rotations, translations,
                 overwrite)
    save_npz(out, frames=frames, vertices=vertices, seconds=seconds)
    return {"frames": len(frames), "seconds_per_frame": float(np.mean(seconds)) if len(frames)
            else 0.0, **asdict(settings)}


def with_overrides(settings: RegistrationSettings, **overrides: Any) -> RegistrationSettings:
    return replace(settings, **{k: v for k, v in overrides.items() if v is not None})


# --------------------------------------------------------------------------- a user's scan

MIN_SCAN_POINTS = 100
MIN_EXTENT_MM = 5.0
MAX_COORDINATE_MM = 1e7  # 10 km from the origin: beyond, the units or the file are wrong


def read_scan(path: str | os.PathLike[str], max_points: int = 8192,
              seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points and normals (estimated with open3d when the file has none) of a scan file."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: scan file does not exist")
    cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points, dtype=np.float64)
    if len(points) == 0:
        raise InputError(f"{path}: the scan is empty (no points could be read)")
    if not np.isfinite(points).all():
        raise InputError(f"{path}: the scan has NaN or inf coordinates")
    largest = float(np.abs(points).max())
    if largest > MAX_COORDINATE_MM:
        raise InputError(f"{path}: a coordinate of {largest:.3g} mm, beyond "
                         f"{MAX_COORDINATE_MM:.0e} mm (10 km): wrong units or a corrupt file")
    extent = float(np.ptp(points, axis=0).max())
    if extent < MIN_EXTENT_MM:
        raise InputError(f"{path}: the scan is {extent:.3g} units across; clothreg expects "
                         "millimetres (a garment is hundreds of mm): convert the scan from metres")
    if len(points) < MIN_SCAN_POINTS:
        raise InputError(f"{path}: only {len(points)} points; at least {MIN_SCAN_POINTS} needed")
    variances = np.linalg.eigvalsh(np.cov(points.T))  # ascending
    if variances[1] < 1e-6 * variances[2]:
        raise InputError(f"{path}: the scan's points lie on a line, not on a surface")
    if not cloud.has_normals():
        spacing = float(np.mean(cloud.compute_nearest_neighbor_distance()))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=8 * spacing,
                                                                    max_nn=30))
    normals = np.asarray(cloud.normals, dtype=np.float64)
    if len(points) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(points), max_points,
                                                          replace=False))
        points, normals = points[keep], normals[keep]
    return points, normals


def rigid_icp(source: np.ndarray, target: np.ndarray,
              iterations: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Rigid ICP (open3d, point-to-point) from ``source`` onto ``target``: (R, t)."""
    import open3d as o3d

    def cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))

    init = np.eye(4)
    init[:3, 3] = target.mean(axis=0) - source.mean(axis=0)
    threshold = float(np.ptp(target, axis=0).max()) * 0.1
    result = o3d.pipelines.registration.registration_icp(
        cloud(source), cloud(target), threshold, init,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations))
    return result.transformation[:3, :3].copy(), result.transformation[:3, 3].copy()


@dataclass(frozen=True)
class AlignedScan:
    """A scan in the prior's normalised frame, with the rigid map back to its own."""

    points: np.ndarray  # [P, 3] normalised frame, mm
    normals: np.ndarray  # [P, 3]
    rotation: np.ndarray  # normalised -> scan coordinates
    translation: np.ndarray

    def to_world(self, vertices: np.ndarray) -> np.ndarray:
        from clothreg.procrustes import apply_rigid

        return apply_rigid(np.asarray(vertices, dtype=np.float64), self.rotation,
                           self.translation)

    def to_normalized(self, points: np.ndarray) -> np.ndarray:
        from clothreg.procrustes import apply_rigid, invert_rigid

        return apply_rigid(np.asarray(points, dtype=np.float64),
                           *invert_rigid(self.rotation, self.translation))

    def moved(self, rotation: np.ndarray, translation: np.ndarray) -> AlignedScan:
        """This scan with its normalised frame moved by x -> R x + t (the world unchanged)."""
        back = self.rotation @ rotation.T  # new normalised -> scan coordinates
        return AlignedScan(self.points @ rotation.T + translation, self.normals @ rotation.T,
                           back, self.translation - back @ translation)


def align_scan(mean: np.ndarray, points: np.ndarray, normals: np.ndarray,
               align: bool = True) -> AlignedScan:
    """Bring a scan into the normalised frame by rigid ICP of the mean shape onto it."""
    from clothreg.procrustes import apply_rigid, invert_rigid

    rotation, translation = rigid_icp(mean, points) if align else (np.eye(3), np.zeros(3))
    to_normalized = invert_rigid(rotation, translation)
    return AlignedScan(apply_rigid(np.asarray(points, dtype=np.float64), *to_normalized),
                       normals @ rotation, rotation, translation)


def read_targets(path: str | os.PathLike[str], n_vertices: int) -> np.ndarray:
    """Per-vertex coarse targets: a mesh in the template's topology or an [V, 3] .npy."""
    path = Path(path)
    if path.suffix == ".npy":
        targets = load_npy(path, "coarse targets")
    else:
        from clothreg.ingest import read_frame

        targets = read_frame(path)[0]
    if targets.shape != (n_vertices, 3):
        raise InputError(f"{path}: targets have shape {targets.shape}, the template has "
                         f"{n_vertices} vertices")
    return targets


def register_scan_stage(prior_dir: str | os.PathLike[str], scan_path: str | os.PathLike[str],
                        out_path: str | os.PathLike[str], settings: RegistrationSettings,
                        targets_path: str | os.PathLike[str] | None = None, align: bool = True,
                        seed: int = 0) -> np.ndarray:
    """Register the template to one scan (world coordinates, mm); writes a PLY mesh.

    With ``align`` the scan is first brought into the prior's normalised frame by rigid
    ICP of the mean shape; the result is mapped back to the scan's coordinates. Without
    ``targets_path`` the rigidly aligned mean shape serves as the coarse targets.
    """
    import trimesh

    from clothreg.atomic import atomic_path
    from clothreg.prior.model import load_prior

    prior = load_prior(prior_dir, device=resolve_device(settings.device)).requires_grad_(False)
    mean = prior.layout.mean.cpu().numpy().astype(np.float64)
    scan = align_scan(mean, *read_scan(scan_path, seed=seed), align=align)
    if targets_path is not None:
        targets = scan.to_normalized(read_targets(targets_path, len(mean)))
    else:
        targets = mean
    vertices, _ = register_frames(prior, np.zeros(1, dtype=np.int64), scan.points[None],
                                  scan.normals[None], targets[None], settings, seed,
                                  progress=False)
    world = scan.to_world(vertices[0])
    with atomic_path(out_path) as tmp:
        trimesh.Trimesh(world, prior.layout.faces, process=False).export(tmp)
    return world
