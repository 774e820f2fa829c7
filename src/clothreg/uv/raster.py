"""Rasterising UV charts at the pixel centres, and bilinear footprints (numpy/scipy only).

Pixel (row, col) has its centre at UV ``u = (col + 0.5) / R``, ``v = 1 - (row + 0.5) / R``
(row 0 is the top of the image); see :mod:`clothreg.uv`.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from clothreg.errors import InputError


def pixel_coords(uvs: np.ndarray, resolution: int) -> np.ndarray:
    """UV [.., 2] -> continuous pixel coordinates (x = col, y = row) of the pixel centres."""
    x = uvs[..., 0] * resolution - 0.5
    y = (1.0 - uvs[..., 1]) * resolution - 0.5
    return np.stack([x, y], axis=-1)


def _nearest_on_segments(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray,
                                                                               np.ndarray]:
    """Squared distance from p to segment ab and the segment parameter t (all [N])."""
    ab = b - a
    denom = np.maximum((ab * ab).sum(-1), 1e-30)
    t = np.clip(((p - a) * ab).sum(-1) / denom, 0.0, 1.0)
    d = p - (a + t[:, None] * ab)
    return (d * d).sum(-1), t


def rasterize(uv_px: np.ndarray, face_corners: np.ndarray, resolution: int,
              dilation: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rasterise UV triangles (in pixel coordinates) at the pixel centres.

    Returns, for every pixel within ``dilation`` pixels of a triangle: its flat index
    [P], the three corner indices of its (nearest) triangle [P, 3], the barycentric
    weights of the nearest point of that triangle [P, 3] and the distance in pixels [P]
    (0 where the centre is covered). Written with numpy (not a GL rasteriser) because
    we need exact barycentrics and the nearest-triangle rule for the border ring.
    """
    tri = uv_px[face_corners]  # [F, 3, 2]
    lo = np.floor(tri.min(axis=1) - dilation).astype(np.int64)
    hi = np.ceil(tri.max(axis=1) + dilation).astype(np.int64)
    lo = np.clip(lo, 0, resolution - 1)
    hi = np.clip(hi, 0, resolution - 1)
    nx = hi[:, 0] - lo[:, 0] + 1
    ny = hi[:, 1] - lo[:, 1] + 1
    counts = nx * ny
    face = np.repeat(np.arange(len(tri)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    col = lo[face, 0] + local % nx[face]
    row = lo[face, 1] + local // nx[face]
    p = np.stack([col, row], axis=1).astype(np.float64)
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]

    # Barycentrics (unclamped) of the pixel centre; degenerate triangles never "cover".
    v0, v1, v2 = b - a, c - a, p - a
    det = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    safe = np.where(np.abs(det) > 1e-14, det, 1.0)
    wb = (v2[:, 0] * v1[:, 1] - v2[:, 1] * v1[:, 0]) / safe
    wc = (v0[:, 0] * v2[:, 1] - v0[:, 1] * v2[:, 0]) / safe
    wa = 1.0 - wb - wc
    bary = np.stack([wa, wb, wc], axis=1)
    eps = 1e-9
    inside = (np.abs(det) > 1e-14) & (bary >= -eps).all(axis=1)

    # Outside: the nearest point on the three edges.
    dists, ts = [], []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        d2, t = _nearest_on_segments(p, tri[face, i], tri[face, j])
        dists.append(d2)
        ts.append(t)
    dists = np.stack(dists, axis=1)
    edge = dists.argmin(axis=1)
    t = np.stack(ts, axis=1)[np.arange(len(p)), edge]
    near = np.zeros_like(bary)
    first = np.array([0, 1, 2])[edge]
    second = np.array([1, 2, 0])[edge]
    near[np.arange(len(p)), first] = 1.0 - t
    near[np.arange(len(p)), second] += t
    dist = np.sqrt(dists[np.arange(len(p)), edge])
    dist = np.where(inside, 0.0, dist)
    weights = np.where(inside[:, None], np.clip(bary, 0.0, None), near)
    weights /= weights.sum(axis=1, keepdims=True)

    keep = dist <= dilation
    pixel = (row * resolution + col)[keep]
    face, weights, dist = face[keep], weights[keep], dist[keep]
    # One triangle per pixel: the nearest (covering) one; ties go to the lower face id.
    order = np.lexsort((face, dist, pixel))
    pixel, face, weights, dist = pixel[order], face[order], weights[order], dist[order]
    first_of_pixel = np.concatenate([[True], pixel[1:] != pixel[:-1]])
    return (pixel[first_of_pixel], face_corners[face[first_of_pixel]],
            weights[first_of_pixel], dist[first_of_pixel])


def wedge_charts(face_wedges: np.ndarray, n_wedges: int) -> np.ndarray:
    """[W] UV chart (island) id of every wedge: connected components of the UV faces."""
    from scipy.sparse.csgraph import connected_components

    a = face_wedges[:, [0, 1, 2]].ravel()
    b = face_wedges[:, [1, 2, 0]].ravel()
    graph = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(n_wedges, n_wedges))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def bilinear_footprints(uv_px: np.ndarray, valid: np.ndarray, resolution: int,
                        point_chart: np.ndarray | None = None,
                        pixel_chart: np.ndarray | None = None,
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear sampling matrix rows: (row id, flat pixel, weight) for every point.

    Footprint pixels that are not ``valid`` (off the grid or not baked) are dropped and
    the remaining weights renormalised, so a point never reads a pixel with no value.
    With ``point_chart`` [N] and ``pixel_chart`` [R²], a point also ignores pixels baked
    from another UV chart (charts closer than a pixel would otherwise bleed into each
    other), unless its whole footprint lies in other charts.
    """
    if point_chart is not None and pixel_chart is not None:
        same = bilinear_footprints(uv_px, valid, resolution)
        keep = pixel_chart[same[1]] == point_chart[same[0]]
        has_own = np.bincount(same[0][keep], weights=same[2][keep],
                              minlength=len(uv_px)) > 0.05
        keep |= ~has_own[same[0]]
        rows, pixels, weights = same[0][keep], same[1][keep], same[2][keep]
        total = np.bincount(rows, weights=weights, minlength=len(uv_px))
        return rows, pixels, weights / total[rows]
    x0 = np.floor(uv_px[:, 0]).astype(np.int64)
    y0 = np.floor(uv_px[:, 1]).astype(np.int64)
    fx = uv_px[:, 0] - x0
    fy = uv_px[:, 1] - y0
    rows, pixels, weights = [], [], []
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        cx, cy = x0 + dx, y0 + dy
        w = (fx if dx else 1.0 - fx) * (fy if dy else 1.0 - fy)
        inside = (cx >= 0) & (cx < resolution) & (cy >= 0) & (cy < resolution)
        flat = np.where(inside, cy * resolution + cx, 0)
        ok = inside & valid[flat]
        rows.append(np.flatnonzero(ok))
        pixels.append(flat[ok])
        weights.append(w[ok])
    rows = np.concatenate(rows)
    pixels = np.concatenate(pixels)
    weights = np.concatenate(weights)
    total = np.bincount(rows, weights=weights, minlength=len(uv_px))
    if (total[rows] <= 0).any() or np.bincount(rows, minlength=len(uv_px)).min() == 0:
        missing = np.flatnonzero(np.bincount(rows, weights=weights, minlength=len(uv_px)) <= 1e-12)
        raise InputError(f"{len(missing)} UV points read no baked pixel (e.g. point "
                         f"{missing[0]}); increase uv.dilation")
    return rows, pixels, weights / total[rows]
