# The paper's settings (Guo et al., 3DV 2024): 256x256 UV maps, T = 1000,
# S = 50, tau = 20, 100k prior iterations. For GPU nodes or a SLURM cluster
# (`snakemake --profile profiles/slurm --configfile config/paper.yaml`).
run: paper
seed: 0
mlflow:
  tracking_uri: null
garments:
  tshirt1: {source: simulate, pattern: tshirt1}
  tshirt2: {source: simulate, pattern: tshirt2}
  skirt1: {source: simulate, pattern: skirt1}
  skirt2: {source: simulate, pattern: skirt2}
normalize:
  tol_mm: 1.0e-5
  max_iter: 200
