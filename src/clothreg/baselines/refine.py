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
recomputed every ``correspondence_every`` iterations with a k-d tree instead of a dense
``cdist`` per iteration (the refinement must cost under a second per frame on a CPU).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from scipy.spatial import cKDTree

from clothreg.baselines.settings import RefineSettings
from clothreg.errors import ConfigError
from clothreg.registration.guidance import huber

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


class _SymmetricApply(torch.autograd.Function):
    """y = M x for a fixed symmetric scipy matrix M (backward: M g); far faster on CPU than
    torch's sparse products for the [V, 3] operands here."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, matrix: sp.csr_matrix) -> torch.Tensor:
        ctx.matrix = matrix
        return torch.as_tensor(matrix @ x.detach().double().numpy(), dtype=x.dtype)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return torch.as_tensor(ctx.matrix @ grad.double().numpy(), dtype=grad.dtype), None


class _SymmetricSolve(torch.autograd.Function):
    """v = M⁻¹ u for a fixed symmetric M (factorised once); the backward is the same solve."""

    @staticmethod
    def forward(ctx, u: torch.Tensor, solve: Any) -> torch.Tensor:
        ctx.solve = solve
        return torch.as_tensor(solve(u.detach().double().numpy()), dtype=u.dtype)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return torch.as_tensor(ctx.solve(grad.double().numpy()), dtype=grad.dtype), None


# --------------------------------------------------------------------------- energies


def point_to_plane_energy(vertices: torch.Tensor, points: torch.Tensor, normals: torch.Tensor,
                          nearest: torch.Tensor, delta: float) -> torch.Tensor:
    """Σ_p ϱ((y_p − v_{N(p)})ᵀ n_p) with fixed nearest vertices N(p) (as ICP)."""
    offsets = ((points - vertices[nearest]) * normals).sum(-1)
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
        cov = torch.zeros(len(rest), 3, 3, dtype=vertices.dtype)
        cov.index_add_(0, i, w[:, None, None] * e_cur[:, :, None] * e_rest[:, None, :])
        u, _, vh = torch.linalg.svd(cov)
        rotation = u @ vh
        flip = torch.linalg.det(rotation) < 0
        if flip.any():
            u = u.clone()
            u[flip, :, -1] *= -1
            rotation = u @ vh
    return rotation


def arap_energy(vertices: torch.Tensor, rest: torch.Tensor, rotations: torch.Tensor,
                i: torch.Tensor, j: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    e_rest = torch.einsum("eab,eb->ea", rotations[i], rest[i] - rest[j])
    residual = (vertices[i] - vertices[j]) - e_rest
    return (w * (residual * residual).sum(-1)).sum()


# --------------------------------------------------------------------------- refinement


@dataclass
class Refiner:
    """One refinement method for one template (matrices built once, frames refined in turn)."""

    method: str
    faces: np.ndarray
    rest: np.ndarray  # [V, 3] mm: the template's mean shape (ARAP's rest shape)
    settings: RefineSettings

    def __post_init__(self) -> None:
        if self.method not in REFINEMENTS:
            raise ConfigError(f"refinement {self.method!r}; known: {REFINEMENTS}")
        unit = self.settings.unit_mm
        n = len(self.rest)
        self._rest = torch.as_tensor(self.rest / unit, dtype=torch.float32)
        if self.method == "lap_reg":
            self._laplacian = cotan_laplacian(self.rest, self.faces)
        elif self.method == "lap_precond":
            matrix = precond_matrix(n, self.faces, self.settings.lambda_precond)
            self._matrix = sp.csr_matrix(matrix)
            self._solve = spla.factorized(matrix)
        else:
            i, j, w = arap_edges(self.rest, self.faces)
            self._edges = (torch.as_tensor(i), torch.as_tensor(j),
                           torch.as_tensor(w, dtype=torch.float32))

    def refine(self, start: np.ndarray, points: np.ndarray, normals: np.ndarray,
               seed: int = 0) -> tuple[np.ndarray, list[float]]:
        """Refine one frame: start [V, 3] mm (SyNoRiM), scan [P, 3] -> ([V, 3] mm, energies)."""
        s = self.settings
        unit = s.unit_mm
        points, normals = np.asarray(points), np.asarray(normals)
        if s.scan_points and len(points) > s.scan_points:
            keep = np.random.default_rng(seed).choice(len(points), s.scan_points, replace=False)
            points, normals = points[keep], normals[keep]
        y = torch.as_tensor(points / unit, dtype=torch.float32)
        n = torch.as_tensor(normals, dtype=torch.float32)
        v0 = torch.as_tensor(np.asarray(start) / unit, dtype=torch.float32)
        delta = s.huber_mm / unit

        if self.method == "lap_precond":
            from largesteps.optimize import AdamUniform

            param = _SymmetricApply.apply(v0, self._matrix).clone().requires_grad_(True)
            optimizer: torch.optim.Optimizer = AdamUniform([param], lr=s.lr)

            def vertices() -> torch.Tensor:
                return _SymmetricSolve.apply(param, self._solve)
        else:
            param = v0.clone().requires_grad_(True)
            optimizer = torch.optim.Adam([param], lr=s.lr)

            def vertices() -> torch.Tensor:
                return param

        energies: list[float] = []
        state: dict[str, torch.Tensor] = {}
        for it in range(s.iterations + 1):
            v = vertices()
            if it % s.correspondence_every == 0:
                self.update(v.detach(), y, state)
            energy = self.energy(v, v0, y, n, state, delta)
            energies.append(float(energy.detach()))
            if it == s.iterations:
                break
            optimizer.zero_grad(set_to_none=True)
            energy.backward()
            optimizer.step()
        with torch.no_grad():
            result = vertices().numpy().astype(np.float64) * unit
        return result.astype(np.float32), energies

    def update(self, v: torch.Tensor, points: torch.Tensor, state: dict[str, torch.Tensor]) -> None:
        """The discrete parts held fixed between updates: nearest vertices, ARAP rotations."""
        _, idx = cKDTree(v.numpy()).query(points.numpy())
        state["nearest"] = torch.as_tensor(idx, dtype=torch.long)
        if self.method == "arap":
            state["rotations"] = best_rotations(v, self._rest, *self._edges)

    def energy(self, v: torch.Tensor, v0: torch.Tensor, points: torch.Tensor,
               normals: torch.Tensor, state: dict[str, torch.Tensor],
               delta: float) -> torch.Tensor:
        """The refinement's total energy at vertices ``v`` (optimisation units)."""
        data = point_to_plane_energy(v, points, normals, state["nearest"], delta)
        if self.method == "lap_reg":
            diff = _SymmetricApply.apply(v - v0, self._laplacian)
            return data + self.settings.lambda_lap * (diff * diff).sum(-1).mean()
        if self.method == "arap":
            return data + self.settings.lambda_arap * arap_energy(
                v, self._rest, state["rotations"], *self._edges)
        return data
