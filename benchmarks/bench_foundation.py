"""Ingestion and Procrustes normalisation throughput at the real T-shirt's size."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from clothreg.ingest import ingest
from clothreg.io.obj import write_obj
from clothreg.procrustes import normalize_garment

if TYPE_CHECKING:
    from clothreg.template import Template

N_FRAMES = 100


def synthetic_tshirt_sized(n_side: int = 101) -> Template:
    """A ~10k-vertex sheet with a seam, like the real T-shirt template."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from conftest import grid_template

    return grid_template(n_side)


def run() -> list[dict]:
    template = synthetic_tshirt_sized()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_obj(tmp / "template.obj", template.vertices, template.faces, template.uvs,
                  template.face_wedges)
        (tmp / "frames").mkdir()
        rotations = Rotation.random(N_FRAMES, random_state=0).as_matrix()
        for i in range(N_FRAMES):
            verts = template.vertices + rng.normal(scale=5.0, size=template.vertices.shape)
            verts = verts @ rotations[i].T + rng.normal(scale=300.0, size=3)
            trimesh.Trimesh(verts, template.faces, process=False).export(
                tmp / "frames" / f"{i:04d}.ply")
        start = time.perf_counter()
        ingest(tmp / "frames", tmp / "template.obj", tmp / "data")
        ingest_s = time.perf_counter() - start
        start = time.perf_counter()
        result = normalize_garment(tmp / "data", tmp / "normalized")
        normalize_s = time.perf_counter() - start
    common = {"stage": "foundation", "frames": N_FRAMES, "vertices": template.n_vertices}
    return [
        {**common, "name": "ingest (PLY frames)", "wall_s": ingest_s,
         "throughput": N_FRAMES / ingest_s, "unit": "frames/s"},
        {**common, "name": "procrustes normalisation", "wall_s": normalize_s,
         "throughput": N_FRAMES / normalize_s, "unit": "frames/s",
         "iterations": result.iterations},
    ]
