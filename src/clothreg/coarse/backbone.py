"""A small DGCNN-style point network in plain torch (no MinkowskiEngine, CPU or GPU).

The neighbourhood graph is a static k-nearest-neighbour graph of the input positions
(:mod:`clothreg.neighbours`, on the positions' device; indices carry no gradient). Each
EdgeConv layer applies one linear map to the edge feature [x_i, x_j - x_i] and max-pools
over the neighbours; the linear map is split into a per-point part and a per-neighbour
part so that it costs O(N) matrix products, not O(Nk).
"""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING

import torch
from torch import nn
from torch.nn import functional as F

from clothreg.neighbours import knn_indices

if TYPE_CHECKING:
    from torch.autograd.function import FunctionCtx


def dilated_knn_graphs(points: torch.Tensor, k: int, layers: int,
                       dilation: int) -> torch.Tensor:
    """[layers, N, k] int64 on the points' device: layer l links each point to every
    (dilation**l)-th of its nearest k * dilation**l other points (never itself), so deeper
    layers see wider neighbourhoods at the same cost."""
    n = points.shape[0]
    if n < 2:
        raise ValueError("dilated_knn_graphs needs at least 2 points")
    counts = [min(k * dilation ** layer, n - 1) for layer in range(layers)]
    # One query for the widest layer: the others are its leading columns (column 0, the
    # point itself, dropped).
    nearest = knn_indices(points, points, max(counts) + 1)
    graphs = []
    for count in counts:
        idx = nearest[:, 1:count + 1][:, ::max(1, count // k)][:, :k]
        if idx.shape[1] < k:  # tiny clouds: repeat neighbours so every layer sees k columns
            idx = idx[:, torch.arange(k, device=idx.device) % idx.shape[1]]
        graphs.append(idx)
    return torch.stack(graphs)


def gathered_neighbours(values: torch.Tensor, knn: torch.Tensor,
                        neighbours_first: bool = False) -> torch.Tensor:
    """``values[knn]`` [N, k, C], or [k, N, C] with ``neighbours_first``.

    By ``index_select`` and a view: on CPU that is several times cheaper than advanced
    indexing, and the two layouts suit different reductions (below).
    """
    rows = (knn.T if neighbours_first else knn).reshape(-1)
    shape = (knn.shape[1], knn.shape[0]) if neighbours_first else knn.shape
    return values.index_select(0, rows).view(*shape, values.shape[1])


def neighbour_max(values: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
    """``max_j values[knn[i, j]]`` per channel: [N, C] from [N, C] values and [N, k] knn."""
    if torch.is_grad_enabled() and values.requires_grad:
        return NeighbourMax.apply(values, knn)
    # No gradient to route, so no argmax: torch's max with indices costs ~10x its amax on
    # CPU, and amax is fastest over the leading dimension.
    return gathered_neighbours(values, knn, neighbours_first=True).amax(dim=0)


class NeighbourMax(torch.autograd.Function):
    """:func:`neighbour_max` with a gradient.

    Written out because autograd's max over the gathered [N, k, C] tensor keeps a gradient
    buffer of that size and scatters through it; routing each output's gradient to its
    argmax row directly is exact and a quarter cheaper (CPU, N = 512, k = 12).
    """

    @staticmethod
    def forward(ctx: FunctionCtx, values: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
        # max with indices is fastest over the middle dimension of [N, k, C] on CPU
        best, which = gathered_neighbours(values, knn).max(dim=1)
        ctx.save_for_backward(torch.gather(knn, 1, which))  # the argmax rows of values
        ctx.rows = len(values)
        return best

    @staticmethod
    def backward(ctx: FunctionCtx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        (rows,) = ctx.saved_tensors
        grad_values = grad.new_zeros(ctx.rows, grad.shape[1]).scatter_add_(0, rows, grad)
        return grad_values, None


class EdgeConv(nn.Module):
    """max_j LeakyReLU(LayerNorm(A x_i + B (x_j - x_i))) over the k neighbours j of i.

    ``relative_only`` leading input channels (positions) are left out of ``A x_i``: they
    enter only as offsets, which makes the layer translation invariant in them.
    """

    def __init__(self, in_channels: int, out_channels: int, relative_only: int = 0) -> None:
        super().__init__()
        self.center = nn.Linear(in_channels, out_channels)
        self.neighbor = nn.Linear(in_channels, out_channels, bias=False)
        self.norm = nn.LayerNorm(out_channels)
        mask = torch.ones(in_channels)
        mask[:relative_only] = 0.0
        self.register_buffer("center_mask", mask, persistent=False)

    def forward(self, x: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
        nb = self.neighbor(x)  # [N, C]
        # max_j (a_i + b_j) = a_i + max_j b_j: the per-point part stays out of the
        # [N, k, C] tensor (rounding is monotonic, so the values are the same).
        edge = self.center(x * self.center_mask) - nb + neighbour_max(nb, knn)
        return F.leaky_relu(self.norm(edge), 0.2)


class PointBackbone(nn.Module):
    """Per-point features [N, in] -> [N, out] from local EdgeConvs plus one global feature."""

    def __init__(self, in_channels: int, out_channels: int, width: int = 64,
                 layers: int = 3, relative_only: int = 0) -> None:
        super().__init__()
        chans = [in_channels] + [width] * layers
        self.convs = nn.ModuleList(
            EdgeConv(a, b, relative_only if i == 0 else 0)
            for i, (a, b) in enumerate(itertools.pairwise(chans)))
        local = width * layers
        self.global_mlp = nn.Sequential(nn.Linear(local, 2 * width), nn.LeakyReLU(0.2))
        self.head = nn.Sequential(
            nn.Linear(local + 2 * width, 2 * width), nn.LeakyReLU(0.2),
            nn.Linear(2 * width, width), nn.LeakyReLU(0.2),
            nn.Linear(width, out_channels),
        )

    def forward(self, x: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
        """``knn`` [N, k] (one graph for all layers) or [layers, N, k] (one per layer)."""
        feats = []
        for i, conv in enumerate(self.convs):
            x = conv(x, knn if knn.dim() == 2 else knn[min(i, len(knn) - 1)])
            feats.append(x)
        local = torch.cat(feats, dim=-1)
        glob = self.global_mlp(local.max(dim=0).values)
        return self.head(torch.cat([local, glob.expand(len(local), -1)], dim=-1))
