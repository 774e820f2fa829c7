# The paper's settings (Guo et al., 3DV 2024): 256x256 UV maps, T = 1000,
# S = 50, tau = 20, 100k prior iterations. For GPU nodes or a SLURM cluster
# (`snakemake --profile profiles/slurm --configfile config/paper.yaml`).
run: paper
seed: 0
mlflow:
  tracking_uri: null
  live: true  # hours-long jobs: their runs and training curves in the store as they go
garments:
  # T-shirt 1 on four mannequins: the supplementary's cross-subject study; its other tables,
  # like every other garment's, on one (the paper's Table 2 is one subject per garment)
  tshirt1: {source: simulate, pattern: tshirt1,
            subjects: [subject_00, subject_01, subject_02, subject_03]}
  tshirt2: {source: simulate, pattern: tshirt2}
  skirt1: {source: simulate, pattern: skirt1}
  skirt2: {source: simulate, pattern: skirt2}
simulation:  # paper-like: ~10k vertices (the real template has 10186), every clip
  resolution: 10000
  subjects: [subject_00]
  clips: null
  frames_per_clip: 120
  fps: 30.0
  dt: 0.002
  settle_s: 1.5
normalize:
  tol_mm: 1.0e-5
  max_iter: 200
uv:  # the paper: 256x256 maps
  resolution: 256
  dilation: 2.0
  refine: auto
  fit_box: false
  previews: 8
  threads: 1
prior:  # the paper: 256x256 maps, T = 1000, linear beta 1e-4..0.02, 100k iterations, S = 50, eta = 0
  block_out_channels: [128, 128, 256, 256, 512, 512]
  layers_per_block: 2
  attention_levels: [4]
  mid_attention: true
  norm_num_groups: 32
  prediction: epsilon
  train_timesteps: 1000
  beta_start: 1.0e-4
  beta_end: 0.02
  steps: 100000
  batch_size: 16
  lr: 1.0e-4
  lr_warmup: 1000
  lr_min_ratio: 1.0
  ema_decay: 0.9999
  amp: true
  checkpoint_every: 5000
  log_every: 100
  threads: 4
  device: cuda                 # the paper trains on a GPU; `auto` would fall back to the CPU on a login node
  sample_steps: 50
  eta: 0.0
  quality_samples: 64
prior_variants:  # the prediction study's second prior: the prior block, predicting x0
  prior_x0: {prediction: sample}
splits:
  stride: 20
  offset: 0
  extrapolation_clips: []
  subjects: [subject_00]  # Tables 2-4 and the studies; tshirt1's others: cross_subject
scans:
  backend: egl
  normals: image
  points: 24000
  voxel_mm: 2.0
  normal_neighbours: 16
  train_frames: 1000  # evenly spread; SyNoRiM trains on random subsets of these scans
  quality_every: 20
  rig: {side_cameras: 6, top_cameras: 1, distance_mm: 1500.0, width: 512, height: 512, fx: 600.0, fy: 600.0, up_axis: auto}
  noise: {gaussian: [1.0, 2.0, 3.0, 4.0, 5.0], laplace: [3.0, 4.0, 5.0], reestimate_normals: true}
synorim:  # pairwise SyNoRiM trained to convergence (paper Sec. 4.1)
  threads: 8
  device: cuda
  n_basis: 24
  descriptor_dim: 32
  width: 128
  k: 16
  source_points: 2048
  target_points: 2048
  descriptor_steps: 20000
  basis_steps: 60000
  checkpoint_every: 1000
registration:  # the paper: S = 50, eta = 0, tau = 20 (Table 3 ablates tau; Table 4 keypoints)
  frames_per_job: 50
  threads: 4
  defaults: {sample_steps: 50, tau: 20, rho: 0.3, final_repeats: 5, batch_frames: 16, device: cuda}
  variants:
    ours: {}
    ours_tau40: {tau: 40}
    ours_tau30: {tau: 30}
    ours_tau10: {tau: 10}
    ours_tau0: {tau: 0}
    ours_kp50: {keypoints: 50}
    ours_kp100: {keypoints: 100}
    ours_kp200: {keypoints: 200}
    ours_nostitch: {stitch: false}  # the seams study
    ours_x0: {prior: prior_x0}
evaluation:
  methods: [synorim, ours, ours_tau40, ours_tau30, ours_tau10, ours_tau0, ours_kp50,
            ours_kp100, ours_kp200, lap_reg, lap_precond, arap, 3dcoded, 3dcoded_opt, pca, vae,
            pca_kp50, pca_kp100, pca_kp200, vae_kp50, vae_kp100, vae_kp200]
  figure_frames: 3
experiments:  # the studies beside Table 2, on T-shirt 1 (`snakemake noise`, `table3`, `seams`, `prediction`)
  garments: [tshirt1]
  noise: [synorim, lap_reg, lap_precond, arap, 3dcoded, 3dcoded_opt, pca, vae, ours]  # on every level of scans.noise
  table3: [ours_tau40, ours_tau30, ours, ours_tau10, ours_tau0]  # tau 40 .. 0 (ours: 20)
  seams: [ours, ours_nostitch]
  prediction: [ours, ours_x0]  # the epsilon-prediction prior against prior_x0
  # 4 folds (tshirt1-fold0 .. 3): every model trained on 3 subjects, tested on the 4th
  cross_subject: [synorim, lap_reg, lap_precond, arap, 3dcoded, 3dcoded_opt, pca, vae, ours]
baselines:  # the supplementary's refinement settings; learned baselines at full size
  threads: 4
  device: cuda
  refine: {iterations: 200, lr: 1.0e-3, unit_mm: 1000.0, scan_points: 0, lambda_lap: 1000.0, lambda_precond: 10.0, lambda_arap: 1.0e-3}
  pca: {variance: 0.95}
  vae: {channels: [32, 64, 128, 256, 256, 256], latent_channels: [32, 16, 8, 4], steps: 100000, batch_size: 32, fit_iterations: 500, keypoint_iterations: 500, scan_points: 0}
  coded: {latent: 1024, encoder_width: 64, decoder_width: 1024, input_points: 2500, decoder_vertices: 10186, steps: 100000, batch_size: 32, opt_iterations: 500, opt_points: 16384}
