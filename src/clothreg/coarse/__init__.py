"""Coarse registration: per-vertex targets for the template from a scan.

``synorim``: a pairwise SyNoRiM (learned bases + robust functional maps, Huang et al.,
TPAMI 2022) between the mean template and a scan; ``simple``: the Procrustes-aligned mean
shape and rigid ICP followed by nearest-point snapping. Every method writes
``coarse/<method>/<garment>/<set>.npz`` with ``frames``, ``targets`` [N,V,3], ``seconds``.
"""
