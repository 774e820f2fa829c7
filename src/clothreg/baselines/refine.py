"""SyNoRiM + refinement: point-to-plane optimisation with a hand-crafted shape prior.

The three refinements of the paper's Table 2 (supplementary, "SyNoRiM refinement"): Adam
with step 1e-3 for 200 iterations on the vertex positions, starting from SyNoRiM's dense
targets, minimising the point-to-plane distance to the scan plus

* ``lap_reg``: λ mean_i ‖(L (v − v⁰))_i‖², the Laplacian (differential) coordinates of the
  start shape kept (Sorkine et al. 2004), λ = 1e3;
* ``lap_precond``: no regulariser; the vertices are parameterised as u = (I + λL) v and
  u is optimised with largesteps' ``AdamUniform`` (Nicolet et al. 2021, their Eq. 14),
  λ = 10, L the combinatorial Laplacian;
* ``arap``: λ Σ_i Σ_j w_ij ‖(v_i − v_j) − R_i (p_i − p_j)‖² with the template's mean shape
  p as rest shape and the best rotation R_i per vertex (Sorkine and Alexa 2007),
  λ = 1e-3.

Units: the optimisation runs in metres (``unit_mm`` = 1000 mm per unit): with the paper's
step size of 1e-3 a vertex moves by at most ~1 mm per iteration, the scale the paper's
step and λ values were set for (an Adam step of 1e-3 mm would leave SyNoRiM's result
unchanged). Reductions: the data term is a sum over scan points of the registration's
Huber point-to-plane distance (paper Eq. 7, :mod:`clothreg.registration.guidance`) with
nearest-vertex correspondences; the Laplacian term a mean over vertices (as pytorch3d's
``mesh_laplacian_smoothing``); the ARAP term the sum over edges of Sorkine and Alexa. With
these the paper's λ values balance data and prior on our data; a summed Laplacian term is so
stiff at λ = 1e3 that Adam with a 1 mm step oscillates and its energy rises. Correspondences are
recomputed every ``correspondence_every`` iterations (:mod:`clothreg.neighbours`), not every
iteration (the refinement must cost under a second per frame on a CPU).

Everything runs in torch on the refiner's ``device``: the fixed matrices as float64 torch
sparse matrices, the preconditioner's solve by cholespy's sparse Cholesky factor (CPU or
CUDA, as largesteps uses it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp
import torch

from clothreg.baselines.settings import RefineSettings
from clothreg.errors import ConfigError
from clothreg.neighbours import FixedPoints, nearest_index
from clothreg.registration.guidance import huber, uncovered_plane_offsets
from clothreg.sparse import to_torch_csr

if TYPE_CHECKING:
    from torch.autograd.function import FunctionCtx

REFINEMENTS = ("lap_reg", "lap_precond", "arap")


# --------------------------------------------------------------------------- Laplacians


def cotan_laplacian(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """The (positive semi-definite) cotangent stiffness matrix of robust_laplacian [V, V]."""
    import robust_laplacian

    stiffness, _mass = robust_laplacian.mesh_laplacian(np.asarray(vertices, dtype=np.float64),
                                                       np.asarray(faces, dtype=np.int64))
    return sp.csr_matrix(stiffness)


def uniform_laplacian(n_vertices: int, faces: np.ndarray) -> sp.csr_matrix:
    """The combinatorial Laplacian D − A of the mesh's edge graph [V, V].

    The same matrix as ``largesteps.geometry.laplacian_uniform``, built with scipy because
    that function (and ``compute_matrix``) allocate on CUDA.
    """
    faces = np.asarray(faces, dtype=np.int64)
    i = faces[:, [0, 1, 2]].ravel()
    j = faces[:, [1, 2, 0]].ravel()
    adjacency = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n_vertices, n_vertices)).tocsr()
    adjacency = ((adjacency + adjacency.T) > 0).astype(np.float64)
    degree = sp.diags(np.asarray(adjacency.sum(axis=1)).ravel())
    return sp.csr_matrix(degree - adjacency)


def precond_matrix(n_vertices: int, faces: np.ndarray, lam: float) -> sp.csc_matrix:
    """(I + λL) of Nicolet et al. 2021 (Eq. 14), L combinatorial."""
    return sp.csc_matrix(sp.identity(n_vertices) + lam * uniform_laplacian(n_vertices, faces))


def cholesky_solver(matrix: sp.spmatrix, device: torch.device | str = "cpu") -> Any:
    """cholespy's sparse Cholesky factor of a symmetric positive definite matrix, on
    ``device`` (it solves for right-hand sides on that device)."""
    from cholespy import CholeskySolverD, MatrixType

    coo = sp.coo_matrix(matrix)
    rows, cols = (torch.from_numpy(a.astype(np.int32)).to(device) for a in (coo.row, coo.col))
    values = torch.from_numpy(coo.data.astype(np.float64)).to(device)
    return CholeskySolverD(coo.shape[0], rows, cols, values, MatrixType.COO)


class _SymmetricApply(torch.autograd.Function):
    """y = M x for a fixed symmetric torch sparse matrix M, in float64 (backward: M g)."""

    @staticmethod
    def forward(ctx: FunctionCtx, x: torch.Tensor, matrix: torch.Tensor) -> torch.Tensor:
        ctx.matrix = matrix
        return (matrix @ x.detach().double()).to(x.dtype)

    @staticmethod
    def backward(ctx: FunctionCtx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        return (ctx.matrix @ grad.double()).to(grad.dtype), None


def _solve(solver: Any, rhs: torch.Tensor) -> torch.Tensor:
    rhs64 = rhs.detach().double().contiguous()
    out = torch.empty_like(rhs64)
    solver.solve(rhs64, out)
    return out.to(rhs.dtype)


class _SymmetricSolve(torch.autograd.Function):
    """v = M⁻¹ u for a fixed symmetric M (factorised once); the backward is the same solve."""

    @staticmethod
    def forward(ctx: FunctionCtx, u: torch.Tensor, solver: Any) -> torch.Tensor:
        ctx.solver = solver
        return _solve(solver, u)

    @staticmethod
    def backward(ctx: FunctionCtx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        return _solve(ctx.solver, grad), None


# --------------------------------------------------------------------------- energies


def point_to_plane_energy(vertices: torch.Tensor, points: torch.Tensor, normals: torch.Tensor,
                          nearest: torch.Tensor, delta: float) -> torch.Tensor:
    """Σ_p ϱ((y_p − v_{N(p)})ᵀ n_p) with fixed nearest vertices N(p) (as ICP)."""
    offsets = ((points - vertices.index_select(0, nearest)) * normals).sum(-1)
    return huber(offsets, delta).sum()


def arap_edges(rest: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, w_ij) of every directed edge, w the cotangent weights of the rest shape.

    Negative weights (obtuse triangles) are clamped to 0 so that the energy stays ≥ 0.
    """
    stiffness = sp.coo_matrix(cotan_laplacian(rest, faces))
    off = stiffness.row != stiffness.col
    i, j, w = stiffness.row[off], stiffness.col[off], -stiffness.data[off]
    return i.astype(np.int64), j.astype(np.int64), np.clip(w, 0.0, None)


def best_rotations(vertices: torch.Tensor, rest: torch.Tensor, i: torch.Tensor, j: torch.Tensor,
                   w: torch.Tensor) -> torch.Tensor:
    """ARAP's local step: per vertex the rotation R_i closest to Σ_j w_ij e'_ij e_ijᵀ."""
    with torch.no_grad():
        e_rest = rest[i] - rest[j]
        e_cur = vertices[i] - vertices[j]
        cov = torch.zeros(len(rest), 3, 3, dtype=vertices.dtype, device=vertices.device)
        cov.index_add_(0, i, w[:, None, None] * e_cur[:, :, None] * e_rest[:, None, :])
        u, _, vh = torch.linalg.svd(cov)
        rotation = u @ vh
        flip = torch.linalg.det(rotation) < 0
        if flip.any():
            u = u.clone()
            u[flip, :, -1] *= -1
            rotation = u @ vh
    return rotation


def rotated_rest_edges(rest: torch.Tensor, rotations: torch.Tensor, i: torch.Tensor,
                       j: torch.Tensor) -> torch.Tensor:
    """R_i (p_i − p_j) of every edge: fixed between two rotation updates, so computed once
    for all the iterations between them."""
    return torch.einsum("eab,eb->ea", rotations[i], rest[i] - rest[j])


def arap_energy(vertices: torch.Tensor, rotated_rest: torch.Tensor, i: torch.Tensor,
                j: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Σ_ij w_ij ‖(v_i − v_j) − R_i (p_i − p_j)‖², the rotated rest edges given."""
    # index_select: the same values and gradients as vertices[i], a third cheaper on CPU
    residual = (vertices.index_select(0, i) - vertices.index_select(0, j)) - rotated_rest
    return (w * (residual * residual).sum(-1)).sum()


# --------------------------------------------------------------------------- refinement


@dataclass
class Refiner:
    """One refinement method for one template (matrices built once, frames refined in turn),
    on ``device``."""

    method: str
    faces: np.ndarray
    rest: np.ndarray  # [V, 3] mm: the template's mean shape (ARAP's rest shape)
    settings: RefineSettings
    device: torch.device | str = "cpu"

    def __post_init__(self) -> None:
        if self.method not in REFINEMENTS:
            raise ConfigError(f"refinement {self.method!r}; known: {REFINEMENTS}")
        unit = self.settings.unit_mm
        n = len(self.rest)
        device = self.device
        self._rest = torch.as_tensor(self.rest / unit, dtype=torch.float32, device=device)
        if self.method == "lap_reg":
            self._laplacian = to_torch_csr(cotan_laplacian(self.rest, self.faces), device)
        elif self.method == "lap_precond":
            matrix = precond_matrix(n, self.faces, self.settings.lambda_precond)
            self._matrix = to_torch_csr(matrix, device)
            self._solver = cholesky_solver(matrix, device)
        else:
            i, j, w = arap_edges(self.rest, self.faces)
            self._edges = (torch.as_tensor(i, device=device), torch.as_tensor(j, device=device),
                           torch.as_tensor(w, dtype=torch.float32, device=device))

    def refine(self, start: np.ndarray, points: np.ndarray, normals: np.ndarray,
               seed: int = 0) -> tuple[np.ndarray, list[float]]:
        """Refine one frame: start [V, 3] mm (SyNoRiM), scan [P, 3] -> ([V, 3] mm, energies)."""
        s = self.settings
        unit = s.unit_mm
        points, normals = np.asarray(points), np.asarray(normals)
        if s.scan_points and len(points) > s.scan_points:
            keep = np.random.default_rng(seed).choice(len(points), s.scan_points, replace=False)
            points, normals = points[keep], normals[keep]
        y = torch.as_tensor(points / unit, dtype=torch.float32, device=self.device)
        n = torch.as_tensor(normals, dtype=torch.float32, device=self.device)
        v0 = torch.as_tensor(np.asarray(start) / unit, dtype=torch.float32, device=self.device)
        delta = s.huber_mm / unit

        if self.method == "lap_precond":
            from largesteps.optimize import AdamUniform

            param = _SymmetricApply.apply(v0, self._matrix).clone().requires_grad_(True)
            optimizer: torch.optim.Optimizer = AdamUniform([param], lr=s.lr)

            def vertices() -> torch.Tensor:
                return _SymmetricSolve.apply(param, self._solver)
        else:
            param = v0.clone().requires_grad_(True)
            optimizer = torch.optim.Adam([param], lr=s.lr)

            def vertices() -> torch.Tensor:
                return param

        energies: list[torch.Tensor] = []  # read once at the end: no sync per iteration
        # The unpicked vertices' term searches the scan, which does not move: one tree.
        state: dict[str, Any] = {"scan": FixedPoints(y[None])} if s.uncovered_weight(
            self.method) else {}
        for it in range(s.iterations + 1):
            v = vertices()
            if it % s.correspondence_every == 0:
                self.update(v.detach(), y, state)
            energy = self.energy(v, v0, y, n, state, delta)
            energies.append(energy.detach())
            if it == s.iterations:
                break
            optimizer.zero_grad(set_to_none=True)
            energy.backward()
            optimizer.step()
        with torch.no_grad():
            result = vertices().cpu().numpy().astype(np.float64) * unit
        return result.astype(np.float32), torch.stack(energies).tolist()

    def update(self, v: torch.Tensor, points: torch.Tensor, state: dict[str, Any]) -> None:
        """The discrete parts held fixed between updates: nearest vertices, ARAP rotations."""
        state["nearest"] = nearest_index(points, v)
        if "scan" in state:
            state["nearest_point"] = state["scan"].nearest(v[None])
        if self.method == "arap":
            i, j, w = self._edges
            state["rotated_rest"] = rotated_rest_edges(
                self._rest, best_rotations(v, self._rest, i, j, w), i, j)

    def energy(self, v: torch.Tensor, v0: torch.Tensor, points: torch.Tensor,
               normals: torch.Tensor, state: dict[str, Any],
               delta: float) -> torch.Tensor:
        """The refinement's total energy at vertices ``v`` (optimisation units)."""
        data = point_to_plane_energy(v, points, normals, state["nearest"], delta)
        if "scan" in state:
            uncovered = uncovered_plane_offsets(v[None], points[None], normals[None],
                                                state["nearest"][None], state["nearest_point"])
            weight = self.settings.uncovered_weight(self.method)
            data = data + weight * huber(uncovered, delta).sum()
        if self.method == "lap_reg":
            diff = _SymmetricApply.apply(v - v0, self._laplacian)
            return data + self.settings.lambda_lap * (diff * diff).sum(-1).mean()
        if self.method == "arap":
            return data + self.settings.lambda_arap * arap_energy(
                v, state["rotated_rest"], *self._edges)
        return data
