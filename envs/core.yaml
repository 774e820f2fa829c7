# Data handling, normalisation, metrics (the fit check against the scans: open3d),
# aggregation, figures. Every env lists what its rules' `python -m clothreg` commands
# import (tests/test_envs.py reads the imports).
# Versions = requirements/constraints.txt.
channels: [conda-forge, nodefaults]
dependencies:
  - python=3.11
  - pip
  - pip:
      - numpy==2.4.6
      - scipy==1.17.1
      - pandas==3.1.2
      - pyarrow==26.0.1
      - pyyaml==6.0.4
      - jsonschema==4.26.0
      - tqdm==4.70.1
      - trimesh==5.2.5
      - open3d==0.20.0
      - rtree==1.4.1
      - matplotlib==3.11.2
      - pillow==13.0.0
      - mlflow==3.18.0
      - snakemake==9.27.1
      - safetensors==0.8.0
      - SQLAlchemy==2.0.59
