"""The ``refine="smooth"`` bake: a least-squares correction of the plain bake that makes
the wedges read their vertices' values, regularised by the smoothness of the correction.

Below about 4 baked pixels a wedge the bilinear footprints of neighbouring wedges
overlap, so the minimum-norm correction (``refine="exact"``) can grow large wherever two
wedges fall into one pixel cell. Here the correction C of the bake B is

    C = argmin  w |S (B + C) - A|²  +  |D C|²  +  eps |C|²

(S: wedge sampling [W, P], A: wedge -> vertex [W, V], D: differences between 4-adjacent
baked pixels of one chart, P: baked pixels), i.e. ``(w SᵀS + DᵀD + eps I) C = w Sᵀ(A - S B)``.
Where the reads are independent, ``w`` makes them exact (to about 1 / w); where they
conflict, the correction stays smooth instead of blowing up. The system matrix is sparse
[P, P] and factorised once; C is solved for every vertex column and pruned, so
Φ = B + C stays one sparse matrix (linear, differentiable and on any device).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

SMOOTH_WEIGHT = 1e4  # w: how much more exact reads weigh than a rough correction
SMOOTH_EPS = 1e-6  # keeps the system definite on pixels that no wedge reads
SMOOTH_PRUNE = 1e-5  # correction entries below it are dropped (Φ stays sparse)


def chart_differences(mask: np.ndarray, pixel_chart: np.ndarray, resolution: int,
                      ) -> sp.csr_matrix:
    """D [E, R²]: ``x[q] - x[p]`` for every pair of 4-adjacent baked pixels p, q of one chart
    (differences across a chart border would couple unrelated parts of the garment)."""
    grid = np.arange(resolution * resolution).reshape(resolution, resolution)
    pairs = [(grid[:, :-1].ravel(), grid[:, 1:].ravel()),
             (grid[:-1, :].ravel(), grid[1:, :].ravel())]
    first = np.concatenate([p for p, _ in pairs])
    second = np.concatenate([q for _, q in pairs])
    keep = mask[first] & mask[second] & (pixel_chart[first] == pixel_chart[second])
    first, second = first[keep], second[keep]
    n_edges = len(first)
    rows = np.concatenate([np.arange(n_edges), np.arange(n_edges)])
    return sp.coo_matrix((np.concatenate([-np.ones(n_edges), np.ones(n_edges)]),
                          (rows, np.concatenate([first, second]))),
                         shape=(n_edges, resolution * resolution)).tocsr()


def smooth_correction(bake: sp.csr_matrix, sample: sp.csr_matrix, assign: sp.csr_matrix,
                      differences: sp.csr_matrix, mask: np.ndarray,
                      weight: float = SMOOTH_WEIGHT, eps: float = SMOOTH_EPS,
                      prune: float = SMOOTH_PRUNE, chunk: int = 256) -> sp.csr_matrix:
    """The corrected bake ``B + C`` [R², V] (see the module docstring); ``assign`` is A."""
    import scipy.sparse.linalg as spla
    from scipy.sparse.csgraph import connected_components

    baked = np.flatnonzero(mask)  # unknowns: the baked pixels only
    reads = sample[:, baked].tocsr()
    steps = differences[:, baked].tocsr()
    system = (weight * (reads.T @ reads) + steps.T @ steps
              + eps * sp.identity(len(baked), format="csr")).tocsr()
    rhs = (weight * (reads.T @ (assign - sample @ bake))).tocsr()
    # The system is block diagonal over the charts (no difference or footprint crosses
    # one): factorise each block and solve it only for the vertices it touches.
    n_blocks, block = connected_components(system, directed=False)
    rows, cols, vals = [], [], []
    for b in range(n_blocks):
        members = np.flatnonzero(block == b)
        block_rhs = rhs[members].tocsc()
        touched = np.flatnonzero(np.diff(block_rhs.indptr))
        if len(touched) == 0:
            continue
        # The system is symmetric: a symmetric ordering halves the fill of COLAMD's.
        solve = spla.splu(system[members][:, members].tocsc(), permc_spec="MMD_AT_PLUS_A",
                          diag_pivot_thresh=0.0, options={"SymmetricMode": True}).solve
        for start in range(0, len(touched), chunk):  # bounded memory
            columns = touched[start:start + chunk]
            y = solve(block_rhs[:, columns].toarray())
            r_idx, c_idx = np.nonzero(np.abs(y) >= prune)
            rows.append(baked[members[r_idx]])
            cols.append(columns[c_idx])
            vals.append(y[r_idx, c_idx])
    correction = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                       np.concatenate(cols))),
                               shape=bake.shape).tocsr()
    return (bake + correction).tocsr()
