"""Render grids of meshes for inspection (pyrender, offscreen; OSMesa on CPU)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from clothreg.atomic import atomic_path
from clothreg.scans.rig import look_at_gl


def view_frame(vertices: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0),
               front: tuple[float, float, float] = (0.0, 1.0, 0.0),
               elevation: float = 0.35) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre, unit view direction, up) of a slightly elevated front view.

    Defaults follow the simulator's axes (z up, the body faces +y), which Procrustes
    normalisation keeps (the mean shape starts from a data frame).
    """
    up_v = np.asarray(up, dtype=np.float64)
    view = np.asarray(front, dtype=np.float64) + elevation * up_v
    return vertices.mean(axis=0), view / np.linalg.norm(view), up_v


def render_meshes(meshes: np.ndarray, faces: np.ndarray, size: int = 256,
                  reference: np.ndarray | None = None) -> list[np.ndarray]:
    """One RGB image [size, size, 3] uint8 per mesh [V, 3], all from the same camera
    (framed on ``reference``, default the first mesh)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    import pyrender
    import trimesh

    reference = np.asarray(meshes[0] if reference is None else reference, dtype=np.float64)
    centre, view, up = view_frame(reference)
    radius = np.linalg.norm(reference - centre, axis=1).max()
    yfov = np.pi / 5
    eye = centre + view * radius / np.tan(yfov / 2) * 1.1
    pose = look_at_gl(eye, centre, up)
    side = np.cross(up, view)
    key = look_at_gl(centre + (view + up - side) * radius, centre, up)
    renderer = pyrender.OffscreenRenderer(size, size)
    # pyrender's own shader cache never hits under OSMesa (a program leaked per view).
    from clothreg.scans.render import stable_program_cache

    renderer._renderer._program_cache = stable_program_cache(pyrender)
    material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[0.55, 0.6, 0.72, 1.0],
                                                  metallicFactor=0.0, roughnessFactor=0.8,
                                                  doubleSided=True)
    images = []
    try:
        for vertices in meshes:
            mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), faces, process=False)
            scene = pyrender.Scene(bg_color=[1.0, 1.0, 1.0, 1.0], ambient_light=[0.12] * 3)
            scene.add(pyrender.Mesh.from_trimesh(mesh, material=material, smooth=True))
            scene.add(pyrender.PerspectiveCamera(yfov=yfov, znear=radius * 0.05,
                                                 zfar=radius * 10), pose=pose)
            scene.add(pyrender.DirectionalLight(intensity=2.0), pose=pose)
            # A grazing key light from above-left shows wrinkles as shading.
            scene.add(pyrender.DirectionalLight(intensity=2.5), pose=key)
            color, _ = renderer.render(scene)
            images.append(np.asarray(color[..., :3], dtype=np.uint8))
    finally:
        renderer.delete()
    return images


def save_grid(path: str | os.PathLike[str], images: list[np.ndarray],
              titles: list[str] | None = None, cols: int = 4,
              suptitle: str | None = None) -> None:
    """Tile images into one PNG (matplotlib, titled)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = max(1, min(cols, len(images)))
    rows = int(np.ceil(len(images) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.8 * rows), squeeze=False)
    for i, ax in enumerate(axes.ravel()):
        ax.axis("off")
        if i < len(images):
            ax.imshow(images[i])
            if titles:
                ax.set_title(titles[i], fontsize=8)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def render_grid(path: str | os.PathLike[str], meshes: np.ndarray, faces: np.ndarray,
                titles: list[str] | None = None, cols: int = 4, size: int = 256,
                reference: np.ndarray | None = None, suptitle: str | None = None) -> None:
    """Render ``meshes`` [N, V, 3] and write them as one titled PNG grid."""
    images = render_meshes(meshes, faces, size=size, reference=reference)
    save_grid(path, images, titles=titles, cols=cols, suptitle=suptitle)
