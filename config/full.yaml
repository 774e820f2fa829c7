# Full run: all four garments and every experiment, at a scale a workstation
# finishes in hours.
run: full
seed: 0
mlflow:
  tracking_uri: null
garments:
  tshirt1: {source: simulate, pattern: tshirt1}
  tshirt2: {source: simulate, pattern: tshirt2}
  skirt1: {source: simulate, pattern: skirt1}
  skirt2: {source: simulate, pattern: skirt2}
normalize:
  tol_mm: 1.0e-4
  max_iter: 100
