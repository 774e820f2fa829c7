# Smoke run for the tests: the whole pipeline end to end, tiny, within 5 minutes.
run: smoke
seed: 0
mlflow:
  tracking_uri: null
garments:
  # the second subject only for the cross-subject study
  tshirt1: {source: simulate, pattern: tshirt1, subjects: [subject_00, subject_01]}
  skirt1: {source: simulate, pattern: skirt1}
simulation:  # tiny: ~300 vertices, 2 clips + the rare ones, 12 frames each
  resolution: 300
  subjects: [subject_00]
  clips: {tshirt: [arm_raise, torso_twist], skirt: [walk, torso_twist]}
  frames_per_clip: 12
  fps: 12.0
  dt: 0.004
  settle_s: 0.6
normalize:
  tol_mm: 1.0e-3
  max_iter: 50
uv:  # tiny maps
  resolution: 32
  dilation: 2.0
  refine: auto
  fit_box: false
  previews: 8
  threads: 1
prior:  # tiny: a few dozen steps of a 0.16M-parameter U-Net at 32x32 (seconds)
  block_out_channels: [8, 16, 32]
  norm_num_groups: 8
  steps: 40
  batch_size: 8
  lr: 2.0e-3
  lr_warmup: 5
  ema_decay: 0.99
  checkpoint_every: 20
  log_every: 5
  sample_steps: 10
  grid_samples: 4
  quality_samples: 4
prior_variants:  # the prediction study's second prior: the same, predicting x0
  prior_x0: {prediction: sample}
splits:
  stride: 20
  offset: 0
  extrapolation_clips: []
  subjects: [subject_00]  # Table 2 and the other studies: one subject, as in the paper
scans:
  backend: osmesa
  normals: image
  points: 2048
  voxel_mm: 4.0
  normal_neighbours: 10
  train_frames: 16
  quality_every: 4
  rig: {side_cameras: 6, top_cameras: 1, distance_mm: 1500.0, width: 128, height: 128, fx: 150.0, fy: 150.0, up_axis: auto}
  noise: {gaussian: [2.0], laplace: [], reestimate_normals: true}
synorim:  # tiny: a few dozen steps of 16-channel networks on 256-point subsets
  threads: 1
  width: 16
  k: 10
  source_points: 256
  target_points: 256
  descriptor_steps: 40
  basis_steps: 100
  checkpoint_every: 50
registration:  # tiny: 10 DDIM steps instead of the paper's 50
  frames_per_job: 16  # one shard per variant and garment (each job pays ~5 s of imports)
  defaults: {sample_steps: 10, tau: 4, final_repeats: 2, batch_frames: 4, precision: bf16,
             uncovered_weight: 10.0, unpicked_anchor_weight: 3.0}  # the demo's unpicked-vertex terms
  variants:
    ours: {}
    ours_tau0: {tau: 0}  # the tau ablation at 10 steps: 4 (ours), 0
    ours_nostitch: {stitch: false}
    ours_x0: {prior: prior_x0}  # the prediction study: the x0-prediction prior below
user_scans:  # a user's capture: three tshirt1 test scans exported as world-coordinate PLYs
  tshirt1: results/smoke/scan_ply/tshirt1/test_3
evaluation:
  methods: [mean, icp, synorim, lap_reg, pca, ours]
  figure_frames: 1
  floor_frames: 2
tune:  # the wiring only: one swept value, two iteration counts, two frames per split
  in_all: true
  frames_per_split: 2
  registration: {rho: [0.1]}
  coarse_iterations: [1, 2]
experiments:  # every study on tshirt1 in the default target (CI runs the wiring): 3 more
  garments: [tshirt1]  # registration variants (~40 CPU-s each), one noisy coarse + lap_reg
  noise: [synorim, lap_reg, ours]  # on the clean scans and scans.noise (gaussian 2 mm)
  table3: [ours, ours_tau0]
  seams: [ours, ours_nostitch]
  prediction: [ours, ours_x0]
  cross_subject: [lap_reg, ours]  # 2 folds: each trains a prior and SyNoRiM (2 test frames)
  in_all: true
baselines:  # tiny: only lap_reg and pca are evaluated in the smoke run (seconds)
  threads: 1
  refine: {iterations: 200, scan_points: 2048, uncovered_lap: 3.0}
  pca: {variance: 0.95}
  vae: {channels: [8, 16, 32], latent_channels: [4], steps: 20, batch_size: 4, checkpoint_every: 10, fit_iterations: 10, keypoint_iterations: 10, scan_points: 2048}
  coded: {latent: 32, encoder_width: 16, decoder_width: 64, input_points: 256, steps: 20, batch_size: 4, checkpoint_every: 10, opt_iterations: 10, opt_points: 1024}
