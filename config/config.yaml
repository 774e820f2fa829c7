# Default demo run (`make run`): two garments, the method and its baselines,
# within 30 minutes on 2 CPU cores. Every block is documented in
# workflow/schemas/*.schema.yaml.
run: demo
seed: 0
mlflow:
  tracking_uri: null  # null: $MLFLOW_TRACKING_URI, else sqlite:///results/demo/mlflow.db
garments:
  tshirt1: {source: simulate, pattern: tshirt1}
  skirt1: {source: simulate, pattern: skirt1}
normalize:
  tol_mm: 1.0e-4
  max_iter: 100
