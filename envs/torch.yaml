# Learned models and what reads them: UV baking, diffusion prior (its sample grids render
# with pyrender, from torch.post-deploy.sh as in render.yaml), SyNoRiM, learned baselines,
# registration, floors, tuning. torch: pip install torch==2.13.0 (CPU) or your CUDA build.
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
      - rtree==1.4.1
      - matplotlib==3.11.2
      - pillow==13.0.0
      - mlflow==3.18.0
      - snakemake==9.27.1
      - SQLAlchemy==2.0.59
      - torch==2.13.0
      - safetensors==0.8.0
      - diffusers==0.43.0
      - scikit-learn==1.9.1
      - largesteps==0.2.2
      - cholespy==2.2.0  # imported by the refinements (largesteps pulls it in too)
      - robust_laplacian==1.1.0
      - open3d==0.20.0
      - PyOpenGL==3.1.10
      - networkx==3.6.1
      - pyglet==1.5.31
      - freetype-py==2.5.1
      - ImageIO==2.38.2
      - six==1.17.0
