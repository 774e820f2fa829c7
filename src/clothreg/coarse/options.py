"""The ``synorim`` config block's keys and defaults, and the coarse method names.

Torch-free, so that building the command line (every job's start) imports no model code.
"""

from __future__ import annotations

from typing import Any

# Defaults of the ``synorim`` config block (the schema repeats them with descriptions).
MODEL_KEYS = ("n_basis", "descriptor_dim", "width", "layers", "k", "source_points",
              "target_points", "irls_iterations", "huber_k", "absolute_positions", "dilation")
TRAIN_KEYS = ("descriptor_steps", "basis_steps", "lr", "gt_align_prob", "checkpoint_every",
              "augment_deg", "articulate_prob", "articulate_bends", "articulate_deg",
              "articulate_softness", "bootstrap_prob")
INFER_KEYS = ("threads", "test_passes", "test_iterations", "icp_iterations", "icp_trim")
DEFAULTS: dict[str, Any] = {
    "threads": 2, "absolute_positions": True, "dilation": 1, "n_basis": 24,
    "descriptor_dim": 32, "width": 32, "layers": 3, "k": 12,
    "source_points": 512, "target_points": 512, "irls_iterations": 3, "huber_k": 1.5,
    "descriptor_steps": 150, "basis_steps": 300, "lr": 1e-3, "gt_align_prob": 0.5,
    "checkpoint_every": 100, "augment_deg": 0.0,
    "articulate_prob": 0.5, "articulate_bends": 1, "articulate_deg": 90.0,
    "articulate_softness": 40.0, "bootstrap_prob": 0.5, "test_passes": 4,
    "test_iterations": 3, "icp_iterations": 30,
    "icp_trim": 0.9,
}
METHODS = ("synorim", "mean", "icp")
