"""scipy sparse matrices as torch tensors, for the stages that apply fixed sparse
operators on any device (the UV maps' Φ and Ψ, the refinements' Laplacians)."""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp
import torch


def to_torch_csr(matrix: sp.spmatrix, device: torch.device | str = "cpu",
                 dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """``matrix`` as a torch CSR tensor on ``device`` (CSR: its products with dense
    [N, 3] operands are several times faster than COO's)."""
    csr = sp.csr_matrix(matrix)
    with warnings.catch_warnings():  # "CSR support is in beta": the ops used here are stable
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(
            torch.from_numpy(csr.indptr.astype(np.int64)),
            torch.from_numpy(csr.indices.astype(np.int64)),
            torch.from_numpy(csr.data.astype(np.float64)), size=csr.shape,
        ).to(device=device, dtype=dtype)
