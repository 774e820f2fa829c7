"""One Table-2 baseline on arrays of scans: the trained models loaded, and a solver per
method (refinement of SyNoRiM's targets, PCA or VAE fit, 3D-CODED and its opt. variant).

The workflow's stage around it (files in, files out) is :mod:`clothreg.baselines.stage`.
Every solver runs on ``settings.device`` (models, layout and tensors moved there).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from clothreg.baselines.settings import BaselinesSettings, CodedSettings, VAESettings
from clothreg.device import resolve_device
from clothreg.errors import ConfigError
from clothreg.io.model_folder import load_model_folder
from clothreg.io.read import reading
from clothreg.methods import REFINED, resolve

if TYPE_CHECKING:  # torch: imported where used
    from clothreg.baselines.coded import Coded
    from clothreg.baselines.vae import CompositionalVAE
    from clothreg.uv.layout import UVLayout


def load_vae(model_dir: str | os.PathLike[str], vae: VAESettings,
             device: str = "cpu") -> tuple[CompositionalVAE, UVLayout, VAESettings]:
    """(model, layout, settings) of a trained VAE folder on ``device``: its architecture
    with the fit's settings of ``vae``."""
    from clothreg.baselines.vae import build_vae
    from clothreg.uv.layout import UVLayout

    saved = load_model_folder(model_dir, "vae")
    with reading(saved.config_path, "VAE config"):
        vae = VAESettings.from_dict({**vae.to_dict(), **saved.config["model"]})
        resolution = int(saved.config["resolution"])
    model = saved.load_into(build_vae(vae, resolution)).to(resolve_device(device))
    return model, UVLayout.load(saved.path / "layout.safetensors").to(model.device), vae


def load_coded(model_dir: str | os.PathLike[str], template: np.ndarray,
               coded: CodedSettings, device: str = "cpu") -> tuple[Coded, CodedSettings]:
    """(model, settings) of a trained 3D-CODED folder on ``device``: its architecture with
    the optimisation's settings of ``coded``."""
    from clothreg.baselines.coded import build_coded

    saved = load_model_folder(model_dir, "3dcoded")
    with reading(saved.config_path, "3D-CODED config"):
        coded = CodedSettings.from_dict({**coded.to_dict(), **saved.config["model"]})
        scale_mm = float(saved.config["scale_mm"])
    model = saved.load_into(build_coded(coded, template, scale_mm))
    return model.to(resolve_device(device)), coded


def run_method(method: str, frames: np.ndarray, points: np.ndarray, normals: np.ndarray,
               mean_shape: np.ndarray, faces: np.ndarray, settings: BaselinesSettings,
               seed: int = 0, coarse: np.ndarray | None = None,
               truth: np.ndarray | None = None, model_dir: str | os.PathLike[str] | None = None,
               progress: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """One method on N scans: (vertices [N, V, 3] float32 mm, seconds [N]).

    ``coarse`` [N, V, 3]: SyNoRiM's targets (refinements, pca, vae); ``truth`` [N, V, 3]:
    the ground truth, of which the keypoint variants see N_k vertices.
    """
    from clothreg.template import keypoint_indices

    spec = resolve(method, kind="baseline", where="--method")
    if spec.needs_coarse and coarse is None:
        raise ConfigError(f"baseline {method}: SyNoRiM's targets (--coarse) are needed")
    indices = None
    if spec.keypoints:
        if truth is None:
            raise ConfigError(f"baseline {method}: the ground truth (--normalized) is needed")
        indices = keypoint_indices(len(mean_shape), spec.keypoints, seed)
    if spec.model and model_dir is None:
        raise ConfigError(f"baseline {method}: --model (models/<garment>/{spec.model}) "
                          "is needed")
    one = frame_solver(spec.base, indices, mean_shape, faces, settings, model_dir)
    vertices, seconds = [], []
    for i in tqdm(range(len(frames)), desc=method, unit="frame", disable=not progress):
        begin = time.perf_counter()
        start = None if coarse is None else coarse[i]
        keypoints = None if indices is None else (indices, truth[i][indices])
        vertices.append(one(start, points[i], normals[i], keypoints, seed + int(frames[i])))
        seconds.append(time.perf_counter() - begin)
    if not vertices:
        return np.zeros((0, len(mean_shape), 3), np.float32), np.zeros(0)
    return np.stack(vertices).astype(np.float32), np.asarray(seconds)


def frame_solver(base: str, indices: np.ndarray | None, mean_shape: np.ndarray,
                 faces: np.ndarray, settings: BaselinesSettings,
                 model_dir: str | os.PathLike[str] | None) -> Callable[..., np.ndarray]:
    """A function (start, points, normals, keypoints, seed) -> vertices [V, 3] of a method."""
    if base in REFINED:
        from clothreg.baselines.refine import Refiner

        refiner = Refiner(base, faces, mean_shape, settings.refine,
                          resolve_device(settings.device))
        return lambda start, pts, nrm, kp, s: refiner.refine(start, pts, nrm, seed=s)[0]
    if base == "pca":
        from clothreg.baselines.pca import PCAPrior

        prior = PCAPrior.load(model_dir)

        def pca(start: np.ndarray | None, pts: np.ndarray, nrm: np.ndarray,
                kp: tuple[np.ndarray, np.ndarray] | None, s: int) -> np.ndarray:
            if kp is None:
                return prior.decode(prior.fit_targets(start[None]))[0]
            return prior.decode(prior.fit_targets(kp[1][None], kp[0]))[0]
        return pca
    if base == "vae":
        from clothreg.baselines.vae import encode_mean, fit_codes

        model, layout, vae = load_vae(model_dir, settings.vae, settings.device)

        def vae_fit(start: np.ndarray | None, pts: np.ndarray, nrm: np.ndarray,
                    kp: tuple[np.ndarray, np.ndarray] | None, s: int) -> np.ndarray:
            codes = model.zero_codes(1) if kp is not None else encode_mean(model, layout, start)
            return fit_codes(model, layout, codes, pts, nrm, vae, keypoints=kp, seed=s)[0]
        return vae_fit
    from clothreg.baselines.coded import predict

    model, coded = load_coded(model_dir, mean_shape, settings.coded, settings.device)
    optimise = base == "3dcoded_opt"
    return lambda start, pts, nrm, kp, s: predict(model, pts, coded, optimise, seed=s)[0]
