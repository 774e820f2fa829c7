"""PNG previews of a layout: its mask and a grid of normalised maps."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import numpy as np

from clothreg.atomic import atomic_path

if TYPE_CHECKING:
    from clothreg.uv.layout import UVLayout


def _map_colors(maps: np.ndarray, mask: np.ndarray, spread: float = 3.0) -> np.ndarray:
    """[N, 3, R, R] normalised maps -> uint8 RGB [N, R, R, 3]: 0 is grey, ±spread saturate."""
    rgb = np.clip(0.5 + maps.transpose(0, 2, 3, 1) / (2 * spread), 0.0, 1.0)
    rgb[:, ~mask] = 0.0
    return (rgb * 255).astype(np.uint8)


def _save_png(path: str | os.PathLike[str], image: np.ndarray, min_size: int = 256) -> None:
    from PIL import Image

    zoom = max(1, int(np.ceil(min_size / image.shape[0])))
    image = np.repeat(np.repeat(image, zoom, axis=0), zoom, axis=1)
    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp, format="PNG")


def save_mask_png(path: str | os.PathLike[str], layout: UVLayout) -> None:
    """White: pixel centres inside a UV triangle; grey: the dilated ring; black: unused."""
    r = layout.resolution
    image = np.zeros(r * r, dtype=np.uint8)
    image[layout.mask_flat] = 110
    image[layout.coverage_flat] = 255
    _save_png(path, image.reshape(r, r))


def save_maps_png(path: str | os.PathLike[str], layout: UVLayout, maps: np.ndarray,
                  columns: int = 4) -> None:
    """A grid of a few normalised maps (x, y, z displacement as R, G, B)."""
    r = layout.resolution
    colors = _map_colors(np.asarray(maps, np.float32),
                         layout.mask_flat.reshape(r, r))
    rows = int(np.ceil(len(colors) / columns))
    grid = np.zeros((rows * (r + 2), columns * (r + 2), 3), dtype=np.uint8)
    for i, tile in enumerate(colors):
        y, x = divmod(i, columns)
        grid[y * (r + 2) + 1:y * (r + 2) + 1 + r, x * (r + 2) + 1:x * (r + 2) + 1 + r] = tile
    _save_png(path, grid, min_size=512)
