"""UV displacement maps: the operators Φ (mesh -> map) and Ψ (map -> mesh).

The prior lives on R×R images of the displacement of a mesh from the mean shape
(paper, Sec. 3.1). A :class:`UVLayout` is built once per template and resolution:

* **Φ** (``to_map``) rasterises every UV triangle at the pixel centres: a covered pixel
  holds the barycentric blend of its triangle's three vertex displacements. Pixels
  within ``dilation`` pixels of a chart get the value at the nearest point of the
  nearest triangle, so that every wedge's bilinear footprint reads valid pixels. With
  ``refine="exact"`` the baked values are then corrected (the smallest change, solved
  once with a sparse LU and pre-computed into the matrix) so that bilinear reads at the
  wedges give back the vertex values: the round trip becomes exact, the wedges of a seam
  vertex read the same value and stitch is idempotent. Φ is one sparse matrix [R², V].
  At coarser R, ``refine="lsq"`` solves the same with a ridge (a least-squares
  compromise); ``refine="auto"`` chooses (see :func:`auto_refine`).
* **Ψ** (``to_vertices``) samples the map bilinearly at every wedge's UV and averages the
  wedges of each vertex (the paper's rule for seam vertices): a sparse matrix [V, R²].
  A wedge ignores footprint pixels baked from another UV chart (no bleeding between
  islands closer than a pixel).
* **stitch** = Φ∘Ψ, applied in map space after each denoising step (Sec. 3.2).

Displacements are divided by a per-channel scale (fitted on the training frames,
stored with the layout) so that maps have roughly unit variance.

Map convention: ``maps[b, c, row, col]``, channel c = x, y, z of the displacement;
pixel (row, col) has its centre at UV ``u = (col + 0.5) / R``, ``v = 1 - (row + 0.5) / R``
(row 0 is the top of the image, so saved PNGs are upright). All operators are
batched, differentiable (custom autograd with the transposed matrix) and work on any
device and floating dtype; they are cached per (device, dtype).
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch

from clothreg.atomic import atomic_path
from clothreg.errors import InputError
from clothreg.io.read import reading
from clothreg.template import Template

LAYOUT_VERSION = 1
REFINE_MODES = ("none", "exact", "lsq", "auto")
# refine="auto" solves the exact bake only when there are this many baked pixels per
# wedge: below it footprints overlap so much that the corrections blow up. Between
# LSQ_PIXELS_PER_WEDGE and that, small meshes get the ridge-regularised compromise
# ("lsq"), whose corrections stay below a few times the bake's weights; large meshes at
# coarse R would make one huge coupled system (minutes), so they keep the plain bake.
AUTO_PIXELS_PER_WEDGE = 4.0
LSQ_PIXELS_PER_WEDGE = 0.75
LSQ_MAX_WEDGES = 6000
LSQ_RIDGE = 1e-2
LSQ_PRUNE = 1e-4


def auto_refine(mask_pixels: int, n_wedges: int) -> str:
    """The refinement ``refine="auto"`` picks for a layout (see the constants above)."""
    ratio = mask_pixels / max(n_wedges, 1)
    if ratio >= AUTO_PIXELS_PER_WEDGE:
        return "exact"
    if ratio >= LSQ_PIXELS_PER_WEDGE and n_wedges <= LSQ_MAX_WEDGES:
        return "lsq"
    return "none"


# --------------------------------------------------------------------------- rasterisation


def _pixel_coords(uvs: np.ndarray, resolution: int) -> np.ndarray:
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


# --------------------------------------------------------------------------- operators


def _build_operators(template: Template, resolution: int, dilation: float,
                     refine_iterations: int, prune: float, refine: str, ridge: float,
                     ) -> tuple[sp.csr_matrix, sp.csr_matrix, np.ndarray, np.ndarray, str]:
    """Φ [R², V], wedge sampling S [W, R²] (scipy CSR, float64), mask and coverage [R²],
    and the refinement applied."""
    n_pix = resolution * resolution
    n_vert = template.n_vertices
    uv_px = _pixel_coords(template.uvs, resolution)
    pixel, corners, weights, dist = rasterize(uv_px, template.face_wedges, resolution,
                                              dilation)
    vertex_of_corner = template.wedge_vertex[corners]  # [P, 3]
    bake = sp.coo_matrix((weights.ravel(), (np.repeat(pixel, 3), vertex_of_corner.ravel())),
                         shape=(n_pix, n_vert)).tocsr()
    bake.sum_duplicates()
    mask = np.zeros(n_pix, dtype=bool)
    mask[pixel] = True
    coverage = np.zeros(n_pix, dtype=bool)
    coverage[pixel[dist == 0]] = True
    chart = wedge_charts(template.face_wedges, template.n_wedges)
    pixel_chart = np.full(n_pix, -1, dtype=np.int64)
    pixel_chart[pixel] = chart[corners[:, 0]]

    rows, pix, w = bilinear_footprints(uv_px, mask, resolution, chart, pixel_chart)
    sample = sp.coo_matrix((w, (rows, pix)), shape=(template.n_wedges, n_pix)).tocsr()
    phi = bake
    if refine == "auto":
        refine = auto_refine(int(mask.sum()), template.n_wedges)
    if refine == "exact":
        phi = _refine_exact(bake, sample, template.wedge_vertex, n_vert, ridge, prune)
    elif refine == "lsq":
        phi = _refine_exact(bake, sample, template.wedge_vertex, n_vert, LSQ_RIDGE,
                            max(prune, LSQ_PRUNE))
    elif refine != "none":
        raise InputError(f"uv refine must be one of {REFINE_MODES}, got {refine!r}")
    if refine_iterations > 0:
        phi = _refine_bake(phi, sample, template.wedge_vertex, n_vert, refine_iterations,
                           prune)
    return phi, sample, mask, coverage, refine


def _wedge_assignment(wedge_vertex: np.ndarray, n_vert: int) -> sp.csr_matrix:
    """A [W, V]: the one-hot vertex of every wedge."""
    n_wedges = len(wedge_vertex)
    return sp.coo_matrix((np.ones(n_wedges), (np.arange(n_wedges), wedge_vertex)),
                         shape=(n_wedges, n_vert)).tocsr()


def _refine_exact(bake: sp.csr_matrix, sample: sp.csr_matrix, wedge_vertex: np.ndarray,
                  n_vert: int, ridge: float, prune: float,
                  dense_limit: int = 2500, chunk: int = 512) -> sp.csr_matrix:
    """The smallest change of the bake that makes every wedge read its vertex's value.

    ``Φ = B + Sᵀ Y`` with ``(S Sᵀ + ridge I) Y = A - S B`` (entries below ``prune``
    dropped): then ``S Φ = A``, so Ψ∘Φ is the identity, seam wedges read identical
    values after stitching and stitch is idempotent. S Sᵀ is block diagonal over groups
    of wedges whose footprints share pixels, so each group is solved on its own (dense
    up to ``dense_limit`` wedges, sparse LU above) for the vertices its residual touches.
    Well posed when the footprints are nearly independent, i.e. when pixels are finer
    than the mesh (``refine="auto"`` checks a pixels-per-wedge ratio); at coarse R the
    constraints conflict, ``ridge`` bounds the corrections and the result is a
    least-squares compromise.
    """
    import scipy.sparse.linalg as spla
    from scipy.sparse.csgraph import connected_components

    n_wedges = sample.shape[0]
    gram = (sample @ sample.T).tocsr() + ridge * sp.identity(n_wedges, format="csr")
    n_groups, group = connected_components(gram, directed=False)
    residual = (_wedge_assignment(wedge_vertex, n_vert) - sample @ bake).tocsr()
    residual.eliminate_zeros()
    sizes = np.bincount(group, minlength=n_groups)
    rows, cols, vals = [], [], []
    # Groups of one wedge: a scalar division, vectorised.
    alone = sizes[group] == 1
    single = residual[np.flatnonzero(alone)].tocoo()
    diag = gram.diagonal()
    alone_ids = np.flatnonzero(alone)
    rows.append(alone_ids[single.row])
    cols.append(single.col)
    vals.append(single.data / diag[alone_ids[single.row]])
    order = np.argsort(group, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(sizes)])
    for g in np.flatnonzero(sizes > 1):
        members = order[bounds[g]:bounds[g + 1]]
        block = residual[members]
        touched = np.unique(block.indices)
        if len(touched) == 0:
            continue
        sub = gram[members][:, members]
        solve = (np.linalg.inv(sub.toarray()).__matmul__ if len(members) <= dense_limit
                 else spla.splu(sub.tocsc()).solve)
        for start in range(0, len(touched), chunk):  # bounded memory for huge groups
            y = solve(block[:, touched[start:start + chunk]].toarray())
            r_idx, c_idx = np.nonzero(np.abs(y) >= prune)
            rows.append(members[r_idx])
            cols.append(touched[start + c_idx])
            vals.append(y[r_idx, c_idx])
    correction = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                       np.concatenate(cols))),
                               shape=(n_wedges, n_vert)).tocsr()
    phi = (bake + sample.T @ correction).tocsr()
    phi.data[np.abs(phi.data) < prune] = 0.0
    phi.eliminate_zeros()
    return phi


def wedge_average(wedge_vertex: np.ndarray, n_vert: int) -> sp.csr_matrix:
    """[V, W] matrix averaging the wedges of each vertex (rows of unused vertices are 0)."""
    counts = np.bincount(wedge_vertex, minlength=n_vert).astype(np.float64)
    n_wedges = len(wedge_vertex)
    return sp.coo_matrix((1.0 / counts[wedge_vertex], (wedge_vertex, np.arange(n_wedges))),
                         shape=(n_vert, n_wedges)).tocsr()


def _refine_bake(bake: sp.csr_matrix, sample: sp.csr_matrix, wedge_vertex: np.ndarray,
                 n_vert: int, iterations: int, prune: float) -> sp.csr_matrix:
    """Correct the bake so that bilinear reads at the wedges return the vertex values.

    Solves ``S Φ = A`` (S: wedge sampling [W, R²], A: wedge -> vertex [W, V]) by
    preconditioned Landweber (Cimmino) steps starting from the plain bake:
    ``Φ <- Φ + Sᵀ D⁻¹ (A - S Φ)`` with D the row sums of S S^T restricted to each wedge's
    row (weighted by how many wedges share a pixel). Only pixels some wedge reads are
    changed; where the constraints conflict (more wedges than pixels in a cell at low R)
    it converges to a least-squares compromise. Entries below ``prune`` are dropped so Φ
    stays sparse.
    """
    assign = _wedge_assignment(wedge_vertex, n_vert)
    # Cimmino step G = Sᵀ diag(1/|s_w|²) scaled by the pixel sharing, which keeps the
    # iteration a contraction (simultaneous projections averaged per pixel).
    row_norm = np.asarray(sample.multiply(sample).sum(axis=1)).ravel()
    share = np.asarray((sample != 0).sum(axis=0)).ravel()
    share = np.maximum(share, 1)
    gain = sp.diags(1.0 / share) @ sample.T @ sp.diags(1.0 / np.maximum(row_norm, 1e-12))
    gain = gain.tocsr()
    phi = bake.copy()
    for _ in range(iterations):
        residual = assign - sample @ phi
        phi = (phi + gain @ residual).tocsr()
        if prune > 0:
            phi.data[np.abs(phi.data) < prune] = 0.0
            phi.eliminate_zeros()
    return phi


def _to_torch_csr(matrix: sp.csr_matrix, device: torch.device,
                  dtype: torch.dtype) -> torch.Tensor:
    matrix = matrix.tocsr()
    with warnings.catch_warnings():  # "CSR support is in beta": the ops used here are stable
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(
            torch.from_numpy(matrix.indptr.astype(np.int64)),
            torch.from_numpy(matrix.indices.astype(np.int64)),
            torch.from_numpy(matrix.data.astype(np.float64)), size=matrix.shape,
            check_invariants=False,
        ).to(device=device, dtype=dtype)


class SparseOperator:
    """A fixed sparse matrix applied to dense tensors on any device and dtype.

    On CPU the product runs in scipy (its CSR kernel is several times faster than
    ``torch.sparse.mm`` for these shapes); on other devices in torch CSR. Copies per
    dtype/device and the transpose are made once, on first use.
    """

    # "auto": scipy on CPU, torch CSR elsewhere; "torch": torch everywhere (tests use it
    # to check the GPU code path on CPU).
    backend = "auto"

    def __init__(self, matrix: sp.csr_matrix, transposed: SparseOperator | None = None):
        self.matrix = matrix.tocsr()
        self._transposed = transposed
        self._copies: dict = {}
        # Row-by-row products avoid transposing the batch; worth it for very sparse rows
        # (Ψ: 4 entries a wedge), while the dense-ish Φ is faster as one product + copy.
        self.by_rows = self.matrix.nnz <= 8 * self.matrix.shape[1]

    @property
    def shape(self) -> tuple[int, int]:
        return self.matrix.shape

    @property
    def T(self) -> SparseOperator:
        if self._transposed is None:
            self._transposed = SparseOperator(self.matrix.T.tocsr(), transposed=self)
        return self._transposed

    def _copy(self, device: torch.device, dtype: torch.dtype) -> sp.csr_matrix | torch.Tensor:
        key = (device, dtype, self.backend)
        if key not in self._copies:
            if device.type == "cpu" and self.backend == "auto":
                np_dtype = torch.empty(0, dtype=dtype).numpy().dtype
                self._copies[key] = self.matrix.astype(np_dtype)
            else:
                self._copies[key] = _to_torch_csr(self.matrix, device, dtype)
        return self._copies[key]

    def apply_rows(self, x: torch.Tensor) -> torch.Tensor:
        """``(A @ x.T).T`` for dense x [K, N]: A applied to every row, giving [K, M].

        No autograd here; see :func:`sparse_apply`.
        """
        matrix = self._copy(x.device, x.dtype)
        if x.device.type != "cpu" or self.backend == "torch":
            return torch.sparse.mm(matrix, x.t().contiguous()).t().contiguous()
        rows = x.detach().contiguous().numpy()
        if self.by_rows:
            out = np.empty((len(rows), self.shape[0]), dtype=rows.dtype)
            for k, row in enumerate(rows):
                out[k] = matrix @ row
            return torch.from_numpy(out)
        product = torch.from_numpy(np.asarray(matrix @ np.ascontiguousarray(rows.T)))
        return product.t().contiguous()


class _SparseApply(torch.autograd.Function):
    """Rows of X times a fixed sparse Aᵀ; the backward pass applies the transposed matrix."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, operator: SparseOperator) -> torch.Tensor:
        ctx.operator = operator
        return operator.apply_rows(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return _SparseApply.apply(grad, ctx.operator.T), None


def sparse_apply(operator: SparseOperator, x: torch.Tensor) -> torch.Tensor:
    """Differentiable ``A`` applied to every row of x [K, N] -> [K, M] (any device/dtype)."""
    return _SparseApply.apply(x, operator)


# --------------------------------------------------------------------------- the layout


@dataclass(eq=False)
class UVLayout:
    """Φ, Ψ and the mask of one template at one resolution (see module docstring).

    Build with :meth:`from_template`; fit the normalisation with :meth:`fit_scale`;
    persist with :meth:`save` / :meth:`load` (safetensors, no pickle).
    """

    resolution: int
    phi: sp.csr_matrix  # [R², V] float64: vertex displacements (mm) -> pixel values (mm)
    sample: sp.csr_matrix  # [W, R²] float64: bilinear read of every wedge
    wedge_vertex: np.ndarray  # [W] int64, the vertex of each wedge
    mask_flat: np.ndarray  # [R²] bool, pixels that carry a value (covered or dilated)
    coverage_flat: np.ndarray  # [R²] bool, pixels whose centre a UV triangle covers
    mean_shape: np.ndarray  # [V, 3] float64, mm
    faces: np.ndarray  # [F, 3] int64 (kept so stages can rebuild meshes)
    scale_mm: np.ndarray = field(default_factory=lambda: np.ones(3))  # [3] per channel
    settings: dict = field(default_factory=dict)
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    _cache: dict = field(default_factory=dict, repr=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_template(cls, template: Template | str | os.PathLike[str], resolution: int,
                      dilation: float = 2.0, refine_iterations: int = 0,
                      prune: float = 1e-7, refine: str = "none",
                      ridge: float = 1e-8, fit_box: bool = False,
                      box_margin: float = 0.02) -> UVLayout:
        """Build the layout of a template (its positions are the mean shape).

        ``template``: a :class:`Template` or the path of a template OBJ with per-corner
        UVs. ``dilation``: how many pixels beyond the charts are filled (>= 1.5 so every
        bilinear footprint is valid). ``refine``: ``"none"`` (the plain barycentric
        bake), ``"exact"`` (the smallest correction of the bake after which every wedge
        reads exactly its vertex's value: exact round trip and seams), ``"lsq"`` (the
        same with a ridge: a least-squares compromise where pixels are too coarse for
        exactness) or ``"auto"`` (exact when there are >= 4 baked pixels per wedge,
        lsq for small meshes at coarser R, else none; see :func:`auto_refine`).
        ``refine_iterations``: further Landweber steps towards the same goal (cheap,
        approximate; 0 = none). ``prune``: matrix entries below it are dropped.
        ``fit_box``: stretch the UVs' bounding box (per axis) to ``[box_margin,
        1 - box_margin]`` before baking, so a layout that leaves much of the unit square
        empty gets more pixels per wedge; the map then no longer lines up with the
        template's texture UVs (use :meth:`layout_uvs`, :attr:`sample`).
        """
        if not isinstance(template, Template):
            template = Template.from_obj(template)
        if resolution < 4:
            raise InputError(f"uv resolution must be >= 4, got {resolution}")
        if (template.uvs < 0).any() or (template.uvs > 1).any():
            raise InputError("template UVs must lie in [0, 1]")
        uv_scale, uv_offset = np.ones(2), np.zeros(2)
        if fit_box:
            lo, hi = template.uvs.min(axis=0), template.uvs.max(axis=0)
            uv_scale = (1.0 - 2.0 * box_margin) / np.maximum(hi - lo, 1e-9)
            uv_offset = box_margin - lo * uv_scale
            template = Template(template.vertices, template.faces,
                                template.uvs * uv_scale + uv_offset, template.face_wedges,
                                template.wedge_vertex)
        phi, sample, mask, coverage, applied = _build_operators(template, resolution, dilation,
                                                       refine_iterations, prune, refine,
                                                       ridge)
        settings = {"dilation": float(dilation), "refine_iterations": int(refine_iterations),
                    "prune": float(prune), "refine": refine, "ridge": float(ridge),
                    "refine_applied": applied, "uv_scale": uv_scale.tolist(),
                    "uv_offset": uv_offset.tolist()}
        return cls(resolution=resolution, phi=phi, sample=sample,
                   wedge_vertex=np.asarray(template.wedge_vertex, np.int64), mask_flat=mask,
                   coverage_flat=coverage, mean_shape=np.asarray(template.vertices, float),
                   faces=np.asarray(template.faces, np.int64), settings=settings)

    # ------------------------------------------------------------------ properties
    @property
    def n_vertices(self) -> int:
        return self.phi.shape[1]

    @property
    def n_wedges(self) -> int:
        return self.sample.shape[0]

    def layout_uvs(self, uvs: np.ndarray) -> np.ndarray:
        """Template UVs [.., 2] -> the UVs this layout's maps use (identity unless the
        layout was built with ``fit_box``)."""
        scale = np.asarray(self.settings.get("uv_scale", [1.0, 1.0]))
        offset = np.asarray(self.settings.get("uv_offset", [0.0, 0.0]))
        return np.asarray(uvs, dtype=np.float64) * scale + offset

    @cached_property
    def psi(self) -> sp.csr_matrix:
        """[V, R²] float64: the wedge reads averaged per vertex (Ψ without scale/mean)."""
        return (wedge_average(self.wedge_vertex, self.n_vertices) @ self.sample).tocsr()

    @property
    def mask(self) -> torch.Tensor:
        """[R, R] bool on the layout's device: pixels that carry a value (charts + ring)."""
        return self._tensor("mask", self.mask_flat.reshape(self.resolution, self.resolution))

    @property
    def coverage(self) -> torch.Tensor:
        """[R, R] bool: pixels whose centre lies inside a UV triangle (no dilation)."""
        return self._tensor("coverage",
                            self.coverage_flat.reshape(self.resolution, self.resolution))

    @property
    def scale(self) -> torch.Tensor:
        """[3] float32 per-channel scale (mm): map value = displacement / scale."""
        return self._tensor("scale", self.scale_mm.astype(np.float32))

    @property
    def mean(self) -> torch.Tensor:
        """[V, 3] float32 mean shape (mm) on the layout's device."""
        return self._tensor("mean", self.mean_shape.astype(np.float32))

    def _tensor(self, name: str, array: np.ndarray) -> torch.Tensor:
        key = (name, self.device)
        if key not in self._cache:
            self._cache[key] = torch.from_numpy(np.ascontiguousarray(array)).to(self.device)
        return self._cache[key]

    def _operator(self, name: str) -> SparseOperator:
        key = ("operator", name)
        if key not in self._cache:
            matrix = {"phi": self.phi, "psi": self.psi, "sample": self.sample}[name]
            self._cache[key] = SparseOperator(matrix)
        return self._cache[key]

    def to(self, device: str | torch.device) -> UVLayout:
        """The same layout with its tensors on ``device`` (operators built lazily there)."""
        return UVLayout(self.resolution, self.phi, self.sample, self.wedge_vertex,
                        self.mask_flat,
                        self.coverage_flat, self.mean_shape, self.faces, self.scale_mm.copy(),
                        dict(self.settings), torch.device(device))

    # ------------------------------------------------------------------ raw operators
    def apply_phi(self, displacement: torch.Tensor) -> torch.Tensor:
        """Raw Φ: displacements [B, V, C] -> maps [B, C, R, R] (same units, no scaling)."""
        batch, n_vert, channels = displacement.shape
        self._check_vertices(n_vert)
        x = displacement.permute(0, 2, 1).reshape(batch * channels, n_vert)
        out = sparse_apply(self._operator("phi"), x)  # [B*C, R²]
        r = self.resolution
        return out.reshape(batch, channels, r, r)

    def apply_psi(self, maps: torch.Tensor) -> torch.Tensor:
        """Raw Ψ: maps [B, C, R, R] -> per-vertex values [B, V, C] (no scaling, no mean)."""
        batch, channels, r, r2 = maps.shape
        if r != self.resolution or r2 != self.resolution:
            raise ValueError(f"maps are {r}x{r2}, layout is {self.resolution}")
        x = maps.reshape(batch * channels, r * r)
        out = sparse_apply(self._operator("psi"), x)  # [B*C, V]
        return out.reshape(batch, channels, self.n_vertices).permute(0, 2, 1)

    def read_wedges(self, maps: torch.Tensor) -> torch.Tensor:
        """Bilinear reads at every wedge: maps [B, C, R, R] -> [B, W, C] (raw, no scaling).

        Ψ is the per-vertex average of these; after :meth:`stitch` the wedges of a seam
        vertex read (nearly) the same value.
        """
        batch, channels, r, _ = maps.shape
        x = maps.reshape(batch * channels, r * r)
        out = sparse_apply(self._operator("sample"), x)  # [B*C, W]
        return out.reshape(batch, channels, self.n_wedges).permute(0, 2, 1)

    def _check_vertices(self, n_vert: int) -> None:
        if n_vert != self.n_vertices:
            raise ValueError(f"expected {self.n_vertices} vertices, got {n_vert}")

    # ------------------------------------------------------------------ public API
    def to_map(self, vertices: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Φ of the displacement from the mean shape, normalised by :attr:`scale`.

        ``vertices``: [B, V, 3] or [V, 3] positions in mm (normalised frame), tensor or
        array (arrays become float32 on the layout's device). Returns maps [B, 3, R, R]
        (a batch of one for [V, 3] input) in units of the per-channel scale; pixels
        outside :attr:`mask` are 0.
        """
        vertices = self._as_tensor(vertices)
        if vertices.ndim == 2:
            vertices = vertices[None]
        mean = self.mean.to(vertices.dtype)
        scale = self.scale.to(vertices.dtype)
        return self.apply_phi((vertices - mean) / scale)

    def to_vertices(self, maps: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Ψ: maps [B, 3, R, R] (normalised) -> vertex positions [B, V, 3] in mm.

        Reads each wedge bilinearly, averages the wedges of a vertex, multiplies by the
        scale and adds the mean shape.
        """
        maps = self._as_tensor(maps)
        if maps.ndim == 3:
            maps = maps[None]
        scale = self.scale.to(maps.dtype)
        return self.apply_psi(maps) * scale + self.mean.to(maps.dtype)

    def stitch(self, maps: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Seam stitching Φ∘Ψ in map space: [B, 3, R, R] -> [B, 3, R, R] (normalised).

        Averages the seam wedges of each vertex and re-bakes, so that both sides of a
        seam carry the same values (the sampler applies it after every step).
        """
        maps = self._as_tensor(maps)
        if maps.ndim == 3:
            maps = maps[None]
        return self.apply_phi(self.apply_psi(maps))

    def _as_tensor(self, value: torch.Tensor | np.ndarray) -> torch.Tensor:
        if isinstance(value, torch.Tensor):
            return value
        return torch.as_tensor(np.asarray(value, dtype=np.float32), device=self.device)

    # ------------------------------------------------------------------ normalisation
    def fit_scale(self, vertices: np.ndarray, floor_mm: float = 1e-3) -> np.ndarray:
        """Set the per-channel scale to the RMS displacement of ``vertices`` [F, V, 3].

        RMS about zero (not the std) so that map value 0 stays the mean shape. Returns
        the scale (mm, [3]).
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        if vertices.ndim != 3 or vertices.shape[1:] != self.mean_shape.shape:
            raise InputError(f"fit_scale: vertices have shape {vertices.shape}, expected "
                             f"[frames, {self.n_vertices}, 3]")
        if len(vertices) == 0:
            raise InputError("fit_scale: no training frames")
        sq = np.zeros(3)
        for frame in vertices:  # frame by frame: vertices may be a memory map
            sq += ((frame - self.mean_shape) ** 2).sum(axis=0)
        rms = np.sqrt(sq / (len(vertices) * self.n_vertices))
        # A channel that barely moves (a flat test garment) would blow up its map values.
        self.scale_mm = np.maximum(rms, max(floor_mm, 0.01 * float(rms.max())))
        self._cache = {k: v for k, v in self._cache.items() if k[0] != "scale"}
        return self.scale_mm

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the layout (operators, mask, mean shape, scale) to ``.safetensors``/``.npz``."""
        path = Path(path)
        arrays = {
            "phi_indptr": self.phi.indptr.astype(np.int64),
            "phi_indices": self.phi.indices.astype(np.int64),
            "phi_data": self.phi.data.astype(np.float64),
            "sample_indptr": self.sample.indptr.astype(np.int64),
            "sample_indices": self.sample.indices.astype(np.int64),
            "sample_data": self.sample.data.astype(np.float64),
            "wedge_vertex": self.wedge_vertex.astype(np.int64),
            "mask": self.mask_flat.astype(np.uint8),
            "coverage": self.coverage_flat.astype(np.uint8),
            "mean_shape": self.mean_shape.astype(np.float64),
            "faces": self.faces.astype(np.int64),
            "scale_mm": self.scale_mm.astype(np.float64),
        }
        meta = {"version": LAYOUT_VERSION, "resolution": self.resolution,
                "n_vertices": self.n_vertices, "settings": self.settings}
        with atomic_path(path) as tmp:
            if path.suffix == ".safetensors":
                from safetensors.numpy import save_file

                # safetensors silently mis-stores non-C-contiguous arrays: make sure.
                arrays = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
                save_file(arrays, str(tmp), metadata={"clothreg_uv": json.dumps(meta)})
            elif path.suffix == ".npz":
                with open(tmp, "wb") as fh:
                    np.savez_compressed(fh, meta=np.array(json.dumps(meta)), **arrays)
            else:
                raise InputError(f"{path}: layout must be .safetensors or .npz")

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> UVLayout:
        """Read a layout written by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such UV layout file")
        with reading(path, "UV layout"):
            if path.suffix == ".safetensors":
                from safetensors import safe_open
                from safetensors.numpy import load_file

                arrays = load_file(str(path))
                with safe_open(str(path), framework="numpy") as fh:
                    meta = json.loads(fh.metadata()["clothreg_uv"])
            else:
                with np.load(path, allow_pickle=False) as npz:
                    arrays = {k: npz[k] for k in npz.files}
                meta = json.loads(str(arrays.pop("meta")))
        r, n_vert = int(meta["resolution"]), int(meta["n_vertices"])
        phi = sp.csr_matrix((arrays["phi_data"], arrays["phi_indices"], arrays["phi_indptr"]),
                            shape=(r * r, n_vert))
        wedge_vertex = arrays["wedge_vertex"].astype(np.int64)
        sample = sp.csr_matrix((arrays["sample_data"], arrays["sample_indices"],
                                arrays["sample_indptr"]), shape=(len(wedge_vertex), r * r))
        return cls(resolution=r, phi=phi, sample=sample, wedge_vertex=wedge_vertex,
                   mask_flat=arrays["mask"].astype(bool),
                   coverage_flat=arrays["coverage"].astype(bool),
                   mean_shape=arrays["mean_shape"], faces=arrays["faces"],
                   scale_mm=arrays["scale_mm"], settings=dict(meta.get("settings", {})))


# --------------------------------------------------------------------------- the stage


def bake_maps(layout: UVLayout, vertices: np.ndarray, out: np.ndarray | None = None,
              batch: int = 32) -> np.ndarray:
    """Normalised maps float32 [N, 3, R, R] of ``vertices`` [N, V, 3] (mm), in batches.

    ``out`` may be a (memory-mapped) array to fill in place.
    """
    r = layout.resolution
    if out is None:
        out = np.empty((len(vertices), 3, r, r), dtype=np.float32)
    with torch.no_grad():
        for start in range(0, len(vertices), batch):
            chunk = torch.from_numpy(np.asarray(vertices[start:start + batch], np.float32))
            out[start:start + batch] = layout.to_map(chunk).numpy()
    return out


def round_trip_errors(layout: UVLayout, vertices: np.ndarray, batch: int = 32) -> np.ndarray:
    """Per-vertex |Ψ(Φ(V)) - V| (mm) [N, V] of ``vertices`` [N, V, 3]."""
    errors = []
    with torch.no_grad():
        for start in range(0, len(vertices), batch):
            chunk = torch.from_numpy(np.asarray(vertices[start:start + batch], np.float64))
            back = layout.to_vertices(layout.to_map(chunk))
            errors.append(torch.linalg.norm(back - chunk, dim=-1).numpy())
    return np.concatenate(errors) if errors else np.zeros((0, layout.n_vertices))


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


def bake_garment(normalized_dir: str | os.PathLike[str], splits_path: str | os.PathLike[str],
                 out_dir: str | os.PathLike[str], resolution: int, dilation: float = 2.0,
                 refine: str = "auto", previews: int = 8,
                 layout_name: str = "layout.safetensors", fit_box: bool = False) -> dict:
    """Stage ``bake_uv``: layout + normalised training maps of one garment.

    Reads the normalised garment folder (template = mean shape) and the split table
    (training frames = split "train"); writes into ``out_dir``: the layout,
    ``maps.npy`` (float32 [N_train, 3, R, R], row i = the i-th training frame in
    ``frames.npy``), ``frames.npy``, ``mask.png``, ``maps.png`` and ``stats.json``.
    Returns the statistics.
    """
    import time

    from clothreg.atomic import save_json, save_npy
    from clothreg.dataset import load_garment
    from clothreg.splits import frames_of, load_splits

    out_dir = Path(out_dir)
    data = load_garment(normalized_dir)
    train = frames_of(load_splits(splits_path), "train")
    if len(train) == 0:
        raise InputError(f"{splits_path}: no training frames")
    if train.min() < 0 or train.max() >= len(data.vertices):
        raise InputError(f"{splits_path}: training frame {int(train.max())} is out of range "
                         f"for {normalized_dir} ({len(data.vertices)} frames)")
    started = time.perf_counter()
    layout = UVLayout.from_template(data.template, resolution, dilation=dilation,
                                    refine=refine, fit_box=fit_box)
    build_s = time.perf_counter() - started
    train_vertices = data.vertices[train]
    layout.fit_scale(train_vertices)

    out_dir.mkdir(parents=True, exist_ok=True)
    maps_path = out_dir / "maps.npy"
    with atomic_path(maps_path) as tmp:
        maps = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32,
                                         shape=(len(train), 3, resolution, resolution))
        bake_maps(layout, train_vertices, out=maps)
        maps.flush()
        pick = np.unique(np.linspace(0, len(train) - 1, min(previews, len(train))).astype(int))
        preview = np.array(maps[pick])
        del maps
    save_npy(out_dir / "frames.npy", train.astype(np.int64))
    layout.save(out_dir / layout_name)
    save_mask_png(out_dir / "mask.png", layout)
    save_maps_png(out_dir / "maps.png", layout, preview)

    check = train_vertices[np.unique(np.linspace(0, len(train) - 1, min(16, len(train)))
                                     .astype(int))]
    errors = round_trip_errors(layout, check)
    disp_rms = float(np.sqrt(((np.asarray(check, np.float64) - layout.mean_shape) ** 2)
                             .sum(-1).mean()))
    stats = {
        "resolution": resolution, "train_frames": len(train),
        "vertices": layout.n_vertices, "wedges": layout.n_wedges,
        "mask_pixels": int(layout.mask_flat.sum()),
        "covered_pixels": int(layout.coverage_flat.sum()),
        "phi_nnz": int(layout.phi.nnz), "refine_applied": layout.settings["refine_applied"],
        "scale_mm": [float(s) for s in layout.scale_mm],
        "round_trip_mean_mm": float(errors.mean()),
        "round_trip_p99_mm": float(np.percentile(errors, 99)),
        "round_trip_max_mm": float(errors.max()),
        "displacement_rms_mm": disp_rms,
        "round_trip_mean_rel": float(errors.mean() / max(disp_rms, 1e-12)),
        "build_seconds": build_s,
    }
    save_json(out_dir / "stats.json", stats)
    return stats
