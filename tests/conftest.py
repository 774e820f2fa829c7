"""Shared fixtures: the real T-shirt in ../shared (skips when absent) and tiny sequences."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("CLOTHREG_SHARED", REPO.parent / "shared"))

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``../shared`` beside the checkout; tests using it skip cleanly where it is absent."""
    if not (SHARED / "data" / "patterned_tshirt" / "template.obj").is_file():
        pytest.skip(f"{SHARED} with data/patterned_tshirt is not available")
    return SHARED


@pytest.fixture(scope="session")
def real_tshirt(shared_dir: Path) -> Path:
    return shared_dir / "data" / "patterned_tshirt"


def grid_template(n: int = 8, seam: bool = True):
    """A small open surface (two UV islands sewn along one edge when ``seam``)."""
    from clothreg.template import Template

    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="xy")
    vertices = np.stack([xs.ravel() * 300.0, ys.ravel() * 300.0,
                         np.sin(xs.ravel() * 3) * 20.0], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    quads = np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], -1).reshape(-1, 4)
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    uv = np.stack([xs.ravel(), ys.ravel()], axis=1) * 0.45
    face_uvs = faces.copy()
    uvs = uv.copy()
    if seam:
        # Faces right of the middle column use a second island: the middle column's
        # vertices get a second wedge.
        right = (vertices[faces].mean(axis=1)[:, 0] > 150.0)
        extra = uv + np.array([0.5, 0.0])
        uvs = np.concatenate([uv, extra])
        face_uvs[right] += n * n
    used = np.unique(face_uvs)
    remap = -np.ones(len(uvs), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return Template.from_arrays(vertices, faces, uvs[used], remap[face_uvs])


@pytest.fixture
def tiny_template():
    return grid_template()


def deforming_sequence(template, n_frames: int = 6, seed: int = 0) -> np.ndarray:
    """Smooth non-rigid deformations of ``template`` (mm), float64 [F, V, 3]."""
    rng = np.random.default_rng(seed)
    v = template.vertices
    frames = []
    for i in range(n_frames):
        bend = np.sin(v[:, 0] / 100.0 + i) * 15.0 * rng.uniform(0.5, 1.5)
        frames.append(v + np.stack([np.zeros_like(bend), 0.2 * bend, bend], axis=1))
    return np.stack(frames)


@pytest.fixture(scope="module")
def tiny_prior(tmp_path_factory):
    """An untrained (random) prior on a small sheet: enough to exercise the machinery."""
    import torch

    from clothreg.prior.model import LAYOUT_FILE, build_unet, save_prior
    from clothreg.prior.settings import PriorSettings
    from clothreg.uv.layout import UVLayout

    folder = tmp_path_factory.mktemp("prior")
    template = grid_template(10)
    layout = UVLayout.from_template(template, 16)
    settings = PriorSettings(block_out_channels=(8, 16), norm_num_groups=4, sample_steps=6)
    torch.manual_seed(0)
    unet = build_unet(settings, 16)
    layout.save(folder / LAYOUT_FILE)
    save_prior(folder, unet, settings, 16, fingerprint="untrained")
    return folder, template


def write_ingest_inputs(folder: Path):
    """A valid tiny ingest input in ``folder``: template.obj and frames/f000..f002.ply."""
    import trimesh

    from clothreg.io.obj import write_obj

    template = grid_template()
    write_obj(folder / "template.obj", template.vertices, template.faces, template.uvs,
              template.face_wedges)
    frames = folder / "frames"
    frames.mkdir()
    for i, verts in enumerate(deforming_sequence(template, n_frames=3)):
        trimesh.Trimesh(verts, template.faces, process=False).export(frames / f"f{i:03d}.ply")
    return template


@pytest.fixture
def logged_params(tmp_path, monkeypatch):
    """The test's stages spool their MLflow runs (no store is opened); called, it gives the
    params of each spooled run, by run name."""
    from clothreg.tracking_spool import RECORD_FILE, SPOOL_ENV

    spool = tmp_path / "mlflow_spool"
    monkeypatch.setenv(SPOOL_ENV, str(spool))

    def read() -> dict[str, dict[str, str]]:
        records = (json.loads(path.read_text()) for path in spool.glob(f"*/{RECORD_FILE}"))
        return {record["name"]: record["params"] for record in records}

    return read
