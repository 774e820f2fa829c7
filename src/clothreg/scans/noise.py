"""Noise models of the robustness experiment (supplementary, "Registration to noisy
point cloud"): y_G = y + N(0, sigma^2 I) and y_L = y + Laplace(0, b I), on point positions."""

from __future__ import annotations

import zlib

import numpy as np

NOISE_KINDS = ("gaussian", "laplace")


def add_noise(points: np.ndarray, kind: str, level: float,
              rng: np.random.Generator) -> np.ndarray:
    """``points`` plus i.i.d. noise per coordinate; ``level``: sigma (Gaussian) or b (Laplace)."""
    if level < 0:
        raise ValueError(f"noise level must be >= 0, got {level}")
    points = np.asarray(points)
    if kind == "gaussian":
        noise = rng.normal(0.0, level, size=points.shape)
    elif kind == "laplace":
        noise = rng.laplace(0.0, level, size=points.shape)
    else:
        raise ValueError(f"unknown noise kind {kind!r}; expected one of {NOISE_KINDS}")
    return (points + noise).astype(points.dtype, copy=False)


def noise_name(kind: str, level: float) -> str:
    """File-name tag of a variant, e.g. ``gaussian_2`` or ``laplace_2.5``."""
    return f"{kind}_{float(level):g}"


def noise_rng(seed: int, garment: str, kind: str, level: float) -> np.random.Generator:
    """A generator of its own per (seed, garment, kind, level): variants are independent
    and each is reproducible on its own (crc32: stable across processes, unlike hash())."""
    tag = zlib.crc32(f"{garment}/{noise_name(kind, level)}".encode())
    return np.random.default_rng([int(seed), tag])
