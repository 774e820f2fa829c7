"""SyNoRiM inference: a target position for every template vertex of every scan.

The networks were trained on random subsets of ``source_points`` template vertices; at
inference the template is cut into random disjoint subsets of that same size (the same
point density the networks saw), so every vertex gets its own prediction. The template
side (descriptors, bases, graphs) does not depend on the scan and is computed once.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch

from clothreg.coarse.settings import InferSettings
from clothreg.coarse.synorim import Encoded, Synorim, make_cloud
from clothreg.coarse.train import check_scan
from clothreg.device import map_on_threads
from clothreg.metrics import area_weighted_vertex_normals


def template_chunks(n_vertices: int, chunk_size: int, seed: int) -> list[np.ndarray]:
    """Random disjoint vertex subsets of about ``chunk_size`` covering every vertex."""
    order = np.random.default_rng(seed).permutation(n_vertices)
    return np.array_split(order, max(1, round(n_vertices / chunk_size)))


class SynorimRegistrar:
    """Callable: (scan points, normals) -> [V, 3] float32 targets in mm, computed on the
    model's device.

    ``passes`` > 1 averages the targets of several random scan subsets and template
    partitions (test-time ensembling: each pass sees only ``target_points`` scan points).
    ``iterations`` > 1 registers again from the previous iteration's result (the template
    warped to its targets), which the networks learn with ``bootstrap_prob`` > 0: a part
    moved far from the template (a sleeve overhead) is first moved partway, then,
    starting nearer, matched to where it is.

    On the CPU the passes run ``workers`` at a time (default: torch's thread count when
    called), each on one thread (:func:`clothreg.device.map_on_threads`): the targets are
    those of one thread, whatever the count.
    """

    def __init__(self, model: Synorim, mean: np.ndarray, faces: np.ndarray, seed: int = 0,
                 passes: int = 1, iterations: int = 1, workers: int | None = None) -> None:
        self.model = model.eval()
        self.seed = seed
        self.faces = np.asarray(faces)
        self.iterations = max(1, iterations)
        self.workers = workers
        self.mean = np.asarray(mean, dtype=np.float64)
        self.partitions = [template_chunks(len(mean), model.config.source_points, seed + p)
                           for p in range(max(1, passes))]
        self.mean_sources = self._encode_sources(self.mean)  # scan-independent: once

    def _map(self, function: Callable, items: list) -> list:
        """``function`` over the passes' items, without gradients, on the CPU's workers
        (which take the caller's grad mode)."""
        on_cpu = self.model.device.type == "cpu"
        workers = (self.workers or torch.get_num_threads()) if on_cpu else 1
        with torch.no_grad():
            return map_on_threads(function, items, workers)

    def _encode(self, points: np.ndarray, normals: np.ndarray) -> Encoded:
        return self.model.encode(make_cloud(points, normals, self.model.config,
                                            self.model.device))

    def _encode_sources(self, vertices: np.ndarray) -> list[list[Encoded]]:
        normals = area_weighted_vertex_normals(vertices, self.faces)
        return self._map(lambda chunks: [self._encode(vertices[idx], normals[idx])
                                         for idx in chunks], self.partitions)

    def _encode_scan(self, points: np.ndarray, normals: np.ndarray) -> list[Encoded]:
        """One random subset of ``target_points`` scan points per pass, encoded."""
        rng = np.random.default_rng(self.seed)
        size = min(self.model.config.target_points, len(points))
        picks = [rng.choice(len(points), size=size, replace=False) for _ in self.partitions]
        return self._map(lambda pick: self._encode(points[pick], normals[pick]), picks)

    def _pass_targets(self, work: tuple[list[Encoded], Encoded]) -> list[np.ndarray]:
        """One pass: the targets of each template chunk, registered to its scan subset."""
        sources, scan = work
        return [self.model.targets_mm(source, self.model.flow(source, scan)["final"])
                for source in sources]

    def _register_from(self, sources: list[list[Encoded]], scan: list[Encoded]) -> np.ndarray:
        passes = self._map(self._pass_targets, list(zip(sources, scan, strict=True)))
        targets = np.zeros_like(self.mean)
        for chunks, chunk_targets in zip(self.partitions, passes, strict=True):
            for idx, chunk_target in zip(chunks, chunk_targets, strict=True):
                targets[idx] += chunk_target
        return targets / len(self.partitions)

    def __call__(self, points: np.ndarray, normals: np.ndarray,
                 where: str = "scan") -> np.ndarray:
        check_scan(points, normals, where)
        scan = self._encode_scan(points, normals)  # the same for every iteration: once
        targets = self._register_from(self.mean_sources, scan)
        for _ in range(self.iterations - 1):
            targets = self._register_from(self._encode_sources(targets), scan)
        return targets.astype(np.float32)


def register_scans(registrar: Callable[..., np.ndarray], frames: np.ndarray,
                   points: np.ndarray, normals: np.ndarray,
                   progress: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Targets [N, V, 3] and seconds [N] for every scan of a set."""
    from tqdm import tqdm

    targets, seconds = [], []
    for i in tqdm(range(len(frames)), desc="coarse", disable=not progress, mininterval=2.0):
        start = time.perf_counter()
        targets.append(registrar(points[i], normals[i], where=f"scan of frame {frames[i]}"))
        seconds.append(time.perf_counter() - start)
    return np.stack(targets).astype(np.float32), np.asarray(seconds, dtype=np.float64)


def synorim_registrar(model: Synorim, mean: np.ndarray, faces: np.ndarray,
                      infer: InferSettings, seed: int) -> SynorimRegistrar:
    """SyNoRiM targets of a loaded model with the given inference settings."""
    return SynorimRegistrar(model, mean, faces, seed=seed, passes=infer.test_passes,
                            iterations=infer.test_iterations)
