"""The paper's Table-2 baselines: SyNoRiM + hand-crafted refinements, PCA, a compositional
VAE and 3D-CODED, with their sparse-keypoint variants (see ``docs/baselines.md``)."""
