"""Registration stages: test-frame shards for the workflow, and a user's single scan.

Targets for the early stage come from a coarse registration (``coarse/<method>/``) or
from N_k ground-truth keypoints (the application experiment); the sampler only sees
guidance terms.
"""

from __future__ import annotations

import os
from dataclasses import asdict
from typing import Any

import numpy as np
import pandas as pd

from clothreg.atomic import atomic_dir, save_npz
from clothreg.coarse.data import load_coarse
from clothreg.device import resolve_device
from clothreg.errors import ConfigError
from clothreg.io.read import read_parquet
from clothreg.prior.quality import seam_gaps
from clothreg.registration.inputs import read_scan, read_targets
from clothreg.registration.pipeline import register_frames
from clothreg.registration.placement import align_scan
from clothreg.registration.residuals import FitThresholds, fit_check
from clothreg.registration.settings import RegistrationSettings
from clothreg.splits import TEST_SPLITS
from clothreg.template import keypoint_indices


def test_frames(split_table: pd.DataFrame) -> pd.DataFrame:
    """The test frames (interpolation then extrapolation), in a fixed order for sharding."""
    rows = split_table[split_table["split"].isin(TEST_SPLITS)]
    return rows.sort_values(["frame"]).reset_index(drop=True)


def shard_frames(split_table: pd.DataFrame, shard: int, frames_per_job: int) -> np.ndarray:
    frames = test_frames(split_table)["frame"].to_numpy()
    return frames[shard * frames_per_job:(shard + 1) * frames_per_job]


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
    prior.check_sample_steps(settings.sample_steps, "--settings: variant")
    gaps: list[np.ndarray] = []  # [B, S] per batch: the seams' opening (the seams study)
    vertices, seconds = register_frames(
        prior, frames, scans.points[rows], scans.normals[rows], early, settings, seed, indices,
        on_maps=lambda maps: gaps.append(seam_gaps(maps.detach().float().cpu(), prior.layout)))
    rotations, translations = load_transforms(normalized_dir)
    write_meshes(mesh_dir, frames, vertices, truth.template.faces, rotations, translations,
                 overwrite)
    save_npz(out, frames=frames, vertices=vertices, seconds=seconds, **seam_gap_columns(gaps))
    return {"frames": len(frames), "seconds_per_frame": float(np.mean(seconds)) if len(frames)
            else 0.0, **asdict(settings)}


def seam_gap_columns(gaps: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Per frame, the mean and the largest seam gap (mm) of [B, S] batches; zeros for a
    template without seams."""
    table = np.concatenate(gaps) if gaps else np.zeros((0, 0))
    if table.shape[1] == 0:
        table = np.zeros((len(table), 1))
    return {"seam_gap_mean_mm": table.mean(1), "seam_gap_max_mm": table.max(1)}


# --------------------------------------------------------------------------- a user's scan

def register_scan_stage(prior_dir: str | os.PathLike[str], scan_path: str | os.PathLike[str],
                        out_path: str | os.PathLike[str], settings: RegistrationSettings,
                        targets_path: str | os.PathLike[str] | None = None, align: bool = True,
                        seed: int = 0,
                        thresholds: FitThresholds | None = None) -> dict[str, Any]:
    """Register the template to one scan (world coordinates, mm); writes a PLY mesh and
    returns its fit check (:func:`fit_check` under ``thresholds``, as ``register --model``'s
    rows).

    With ``align`` the scan is first brought into the prior's normalised frame by rigid
    ICP of the mean shape; the result is mapped back to the scan's coordinates. Without
    ``targets_path`` the rigidly aligned mean shape serves as the coarse targets.
    """
    import trimesh

    from clothreg.atomic import atomic_path
    from clothreg.prior.model import load_prior

    prior = load_prior(prior_dir, device=resolve_device(settings.device)).requires_grad_(False)
    prior.check_sample_steps(settings.sample_steps, "--settings: variant")
    mean = prior.layout.mean.cpu().numpy().astype(np.float64)
    # The targets are read (and checked) before the scan's alignment, the slow part.
    world_targets = None if targets_path is None else read_targets(targets_path, len(mean))
    points, normals = read_scan(scan_path, seed=seed)
    scan = align_scan(mean, points, normals, align=align)
    targets = mean if world_targets is None else scan.to_normalized(world_targets)
    vertices, _ = register_frames(prior, np.zeros(1, dtype=np.int64), scan.points[None],
                                  scan.normals[None], targets[None], settings, seed,
                                  progress=False)
    world = scan.to_world(vertices[0])
    with atomic_path(out_path) as tmp:
        trimesh.Trimesh(world, prior.layout.faces, process=False).export(tmp)
    return fit_check(points, world, prior.layout.faces, thresholds or FitThresholds())
