"""The sparse operators of a layout: building Φ and the wedge sampling S (and refining Φ),
and applying a fixed sparse matrix to torch tensors, differentiably, on any device."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
import torch

from clothreg.errors import InputError
from clothreg.sparse import to_torch_csr
from clothreg.template import Template
from clothreg.uv.raster import bilinear_footprints, pixel_coords, rasterize, wedge_charts
from clothreg.uv.settings import REFINE_MODES
from clothreg.uv.smooth import chart_differences, smooth_correction

if TYPE_CHECKING:
    from torch.autograd.function import FunctionCtx

# refine="auto" solves the exact bake only when there are this many baked pixels per
# wedge: below it footprints overlap so much that the corrections blow up. Between
# LSQ_PIXELS_PER_WEDGE and that, small meshes get the ridge-regularised compromise
# ("lsq"), whose corrections stay below a few times the bake's weights; large meshes
# (the paper's 10k vertices at 256²: 2.3-3.3 pixels a wedge) get the smoothness-
# regularised least squares ("smooth", clothreg.uv.smooth: a sparse factorisation per
# chart instead of huge coupled wedge groups) from SMOOTH_PIXELS_PER_WEDGE up, where it
# was measured (below it, e.g. the real T-shirt at R = 128, the reads conflict).
AUTO_PIXELS_PER_WEDGE = 4.0
LSQ_PIXELS_PER_WEDGE = 0.75
LSQ_MAX_WEDGES = 6000
SMOOTH_PIXELS_PER_WEDGE = 2.0
LSQ_RIDGE = 1e-2
LSQ_PRUNE = 1e-4


def auto_refine(mask_pixels: int, n_wedges: int) -> str:
    """The refinement ``refine="auto"`` picks for a layout (see the constants above)."""
    ratio = mask_pixels / max(n_wedges, 1)
    if ratio >= AUTO_PIXELS_PER_WEDGE:
        return "exact"
    if n_wedges <= LSQ_MAX_WEDGES:
        return "lsq" if ratio >= LSQ_PIXELS_PER_WEDGE else "none"
    return "smooth" if ratio >= SMOOTH_PIXELS_PER_WEDGE else "none"


def build_operators(template: Template, resolution: int, dilation: float,
                    refine_iterations: int, prune: float, refine: str, ridge: float,
                    ) -> tuple[sp.csr_matrix, sp.csr_matrix, np.ndarray, np.ndarray, str]:
    """Φ [R², V], wedge sampling S [W, R²] (scipy CSR, float64), mask and coverage [R²],
    and the refinement applied."""
    n_pix = resolution * resolution
    n_vert = template.n_vertices
    uv_px = pixel_coords(template.uvs, resolution)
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
    elif refine == "smooth":
        phi = smooth_correction(bake, sample, _wedge_assignment(template.wedge_vertex, n_vert),
                                chart_differences(mask, pixel_chart, resolution), mask)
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
                self._copies[key] = to_torch_csr(self.matrix, device, dtype)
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
    def forward(ctx: FunctionCtx, x: torch.Tensor, operator: SparseOperator) -> torch.Tensor:
        ctx.operator = operator
        return operator.apply_rows(x)

    @staticmethod
    def backward(ctx: FunctionCtx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        return _SparseApply.apply(grad, ctx.operator.T), None


def sparse_apply(operator: SparseOperator, x: torch.Tensor) -> torch.Tensor:
    """Differentiable ``A`` applied to every row of x [K, N] -> [K, M] (any device/dtype)."""
    return _SparseApply.apply(x, operator)
