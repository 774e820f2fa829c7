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
simulation:  # 4 subjects x (6 clips + the rare one) x 16 frames = 448 frames per garment, 1.6 s clips
  resolution: 1300
  subjects: [subject_00, subject_01, subject_02, subject_03]
  clips:
    tshirt: [arm_swing, arm_raise, torso_twist, torso_bend, reach, walk]
    skirt: [walk, kick, squat, torso_twist, torso_bend, arm_swing]
  frames_per_clip: 16
  fps: 10.0
  dt: 0.004
  settle_s: 0.8
normalize:
  tol_mm: 1.0e-4
  max_iter: 100
uv:  # 128x128 maps
  resolution: 128
  dilation: 2.0
  refine: auto
  fit_box: false
  previews: 8
  threads: 1
prior:  # 128x128 maps, a mid-size U-Net; a GPU workstation trains it in about an hour
  block_out_channels: [32, 64, 128, 128, 256]
  layers_per_block: 2
  attention_levels: [4]
  mid_attention: true
  norm_num_groups: 32
  steps: 30000
  batch_size: 16
  lr: 2.0e-4
  lr_warmup: 500
  ema_decay: 0.9995
  checkpoint_every: 1000
  log_every: 50
  threads: 4
  sample_steps: 50
  eta: 0.0
  quality_samples: 32
prior_variants:  # the prediction study's second prior: the prior block, predicting x0
  prior_x0: {prediction: sample}
splits:
  stride: 20
  offset: 0
  extrapolation_clips: []
scans:
  backend: osmesa
  normals: image
  points: 24000
  voxel_mm: 2.5
  normal_neighbours: 16
  train_frames: 1000
  quality_every: 10
  rig: {side_cameras: 6, top_cameras: 1, distance_mm: 1500.0, width: 320, height: 320, fx: 375.0, fy: 375.0, up_axis: auto}
  noise: {gaussian: [1.0, 2.0, 3.0, 4.0, 5.0], laplace: [3.0, 4.0, 5.0], reestimate_normals: true}
synorim:
  threads: 4
  n_basis: 24
  width: 64
  k: 16
  source_points: 1024
  target_points: 1024
  descriptor_steps: 2000
  basis_steps: 6000
  checkpoint_every: 500
registration:
  frames_per_job: 16
  defaults: {sample_steps: 50, tau: 20, rho: 0.3, final_repeats: 5, batch_frames: 8}
  variants:
    ours: {}
    ours_tau50: {tau: 50}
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
  methods: [mean, icp, synorim, ours, ours_tau50, ours_tau40, ours_tau30, ours_tau10, ours_tau0,
            ours_kp50, ours_kp100, ours_kp200, lap_reg, lap_precond, arap, 3dcoded,
            3dcoded_opt, pca, vae, pca_kp50, pca_kp100, pca_kp200, vae_kp50, vae_kp100,
            vae_kp200]
  figure_frames: 2
experiments:  # the studies beside Table 2, on T-shirt 1 (`snakemake noise`, `table3`, `seams`, `prediction`, `cross_subject`)
  garments: [tshirt1]
  noise: [synorim, lap_reg, lap_precond, arap, 3dcoded, 3dcoded_opt, pca, vae, ours]  # on every level of scans.noise
  table3: [ours_tau40, ours_tau30, ours, ours_tau10, ours_tau0]  # tau 40 .. 0 (ours: 20)
  seams: [ours, ours_nostitch]
  prediction: [ours, ours_x0]  # the epsilon-prediction prior against prior_x0
  # 4 folds (tshirt1-fold0 .. 3): every model trained on 3 subjects, tested on the 4th
  cross_subject: [synorim, lap_reg, lap_precond, arap, 3dcoded, 3dcoded_opt, pca, vae, ours]
baselines:  # every Table-2 row and the Table-4 keypoint variants, workstation scale
  threads: 2
  refine: {iterations: 200, lr: 1.0e-3, unit_mm: 1000.0, scan_points: 16384, lambda_lap: 1000.0, lambda_precond: 10.0, lambda_arap: 1.0e-3}
  pca: {variance: 0.95}
  vae: {channels: [16, 32, 64, 128, 128], latent_channels: [16, 8, 4], steps: 5000, batch_size: 16, fit_iterations: 200, keypoint_iterations: 200, scan_points: 16384}
  coded: {latent: 512, encoder_width: 64, decoder_width: 512, input_points: 2500, decoder_vertices: 4096, steps: 5000, batch_size: 16, opt_iterations: 200, opt_points: 8192}
