# Smoke run for the tests: the whole pipeline end to end, tiny, within 5 minutes.
run: smoke
seed: 0
mlflow:
  tracking_uri: null
garments:
  tshirt1: {source: simulate, pattern: tshirt1}
  skirt1: {source: simulate, pattern: skirt1}
normalize:
  tol_mm: 1.0e-3
  max_iter: 50
