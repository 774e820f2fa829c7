"""Functional maps between learned bases, and the flows they induce (pure torch).

Convention (as in SyNoRiM): source bases ``phi_s`` [Ns, M], target bases ``phi_t``
[Nt, M]; the map ``C`` [M, M] satisfies ``phi_s[i] @ C ≈ phi_t[j]`` for corresponding
points i <-> j, i.e. it takes a source point's spectral embedding into the target's.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F


def mutual_nearest(desc_s: torch.Tensor, desc_t: torch.Tensor,
                   max_dist: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Index pairs (i, j) where j is i's nearest descriptor and i is j's (cross-check)."""
    dist = torch.cdist(desc_s, desc_t)
    best_dist, best_t = dist.min(dim=1)
    best_s = dist.argmin(dim=0)
    keep = best_s[best_t] == torch.arange(len(desc_s), device=desc_s.device)
    if max_dist is not None:
        keep &= best_dist < max_dist
    source = torch.nonzero(keep).squeeze(1)
    return source, best_t[source]


def huber_weights(residual: torch.Tensor, delta: float | torch.Tensor) -> torch.Tensor:
    """IRLS weights of the Huber loss: 1 inside ``delta``, ``delta / r`` outside."""
    return torch.where(residual <= delta, torch.ones_like(residual),
                       delta / residual.clamp_min(1e-12))


def solve_fmap(phi_s: torch.Tensor, phi_t: torch.Tensor, weights: torch.Tensor | None = None,
               ridge: float = 1e-4) -> torch.Tensor:
    """argmin_C sum_k w_k ||phi_s[k] C - phi_t[k]||^2 + ridge ||C - I||^2 (rows matched).

    The small ridge toward the identity keeps the normal equations well posed when the
    matches do not span all M basis functions; it is differentiable (one linear solve).
    """
    m = phi_s.shape[1]
    w = torch.ones(len(phi_s), dtype=phi_s.dtype, device=phi_s.device) if weights is None \
        else weights
    ws = phi_s * w[:, None]
    scale = (ws * phi_s).sum() / m  # ridge relative to the data term's size
    eye = torch.eye(m, dtype=phi_s.dtype, device=phi_s.device)
    lam = ridge * scale.clamp_min(1e-12)
    return torch.linalg.solve(ws.T @ phi_s + lam * eye, ws.T @ phi_t + lam * eye)


def robust_fmap(phi_s: torch.Tensor, phi_t: torch.Tensor, iterations: int = 3,
                huber_k: float = 1.5, ridge: float = 1e-4) -> tuple[torch.Tensor, torch.Tensor]:
    """Huber-robust functional map by IRLS over matched rows; returns (C, final weights).

    The Huber threshold is ``huber_k`` times the median residual of the current fit, so
    it adapts to the (learned, arbitrary) scale of the bases. Weights are treated as
    constants (detached), the usual IRLS gradient approximation.
    """
    c = solve_fmap(phi_s, phi_t, ridge=ridge)
    weights = torch.ones(len(phi_s), dtype=phi_s.dtype, device=phi_s.device)
    for _ in range(iterations):
        residual = torch.linalg.norm(phi_s @ c - phi_t, dim=1).detach()
        delta = huber_k * residual.median().clamp_min(1e-12)
        weights = huber_weights(residual, delta)
        c = solve_fmap(phi_s, phi_t, weights, ridge=ridge)
    return c, weights


def project_onto_basis(phi: torch.Tensor, values: torch.Tensor,
                       ridge: float = 1e-4) -> torch.Tensor:
    """Coefficients a [M, D] with phi @ a ≈ values, by ridge-regularised least squares."""
    m = phi.shape[1]
    gram = phi.T @ phi
    lam = ridge * torch.diagonal(gram).mean().clamp_min(1e-12)
    return torch.linalg.solve(gram + lam * torch.eye(m, dtype=phi.dtype, device=phi.device),
                              phi.T @ values)


def basis_flow(phi_s: torch.Tensor, phi_t: torch.Tensor, c: torch.Tensor, source: torch.Tensor,
               target: torch.Tensor) -> torch.Tensor:
    """Flow from transferring the target's coordinate functions to the source through C.

    The target positions (centred) are three functions on the target; their basis
    coefficients, mapped by C, evaluated on the source give each source point's target.
    """
    center = target.mean(dim=0, keepdim=True)
    coeffs = project_onto_basis(phi_t, target - center)
    return phi_s @ c @ coeffs + center - source


def soft_correspondence_flow(phi_s: torch.Tensor, phi_t: torch.Tensor, c: torch.Tensor,
                             source: torch.Tensor, target: torch.Tensor,
                             temperature: torch.Tensor | float) -> torch.Tensor:
    """Flow to the softmax-weighted target points nearest in the aligned spectral space."""
    dist = torch.cdist(phi_s @ c, phi_t)
    weights = F.softmax(-dist / temperature, dim=1)
    return weights @ target - source
