# Default demo run (`make run`): two garments, the method and its baselines,
# 20 minutes on 2 CPU cores (README: measured times). Every block is documented in
# workflow/schemas/*.schema.yaml.
run: demo
seed: 0
mlflow:
  tracking_uri: null  # null: $MLFLOW_TRACKING_URI, else sqlite:///results/demo/mlflow.db
garments:
  tshirt1: {source: simulate, pattern: tshirt1}
  skirt1: {source: simulate, pattern: skirt1}
simulation:  # ~1.6k vertices, 6 clips + the rare one, 40 frames each (280 frames per garment)
  resolution: 1600
  subjects: [subject_00]
  clips:
    tshirt: [arm_swing, arm_raise, torso_twist, torso_bend, reach, walk]
    skirt: [walk, kick, squat, torso_twist, torso_bend, arm_swing]
  frames_per_clip: 40
  fps: 25.0
  dt: 0.004
  settle_s: 1.0
normalize:
  tol_mm: 1.0e-4
  max_iter: 100
uv:  # demo: 64x64 maps
  resolution: 64
  dilation: 2.0
  refine: auto
  fit_box: true  # stretch the UV charts over the map: ~6x more pixels per wedge at 64x64
  previews: 8
  threads: 1
prior:  # slim 1M-parameter U-Net at 64x64, batch 16; recipe from the validation study (docs/prior.md)
  block_out_channels: [16, 32, 64, 64]
  layers_per_block: 1
  norm_num_groups: 8
  loss_weighting: min_snr  # the paper's epsilon-prediction, min-SNR-5 weighted
  cpu_bf16: true  # bf16 autocast where the CPU has it: 800 steps in ~4 CPU-min
  steps: 800
  batch_size: 16
  lr: 2.0e-3
  lr_warmup: 50
  ema_decay: 0.995
  checkpoint_every: 100
  log_every: 10
  threads: 1
  sample_steps: 50
  eta: 0.0
  grid_samples: 8
  quality_samples: 12
splits:
  stride: 20  # paper: every 20th frame of the ordinary clips is an interpolation frame
  offset: 0
  extrapolation_clips: []  # besides frames flagged 'extrapolation' by the simulator
  extrapolation_stride: 2  # every other frame of the 40-frame rare clip (80 ms apart): 20 test frames
  validation_offset: -1  # interpolation validation frames half a stride after the test ones
  validation_clips: []  # besides frames flagged 'validation' by the simulator
scans:
  backend: osmesa
  normals: image
  points: 24000
  voxel_mm: 3.0
  normal_neighbours: 12
  train_frames: 150
  validation_frames: 12  # per validation split: what the tune target reads
  quality_every: 10
  rig: {side_cameras: 6, top_cameras: 1, distance_mm: 1500.0, width: 256, height: 256, fx: 300.0, fy: 300.0, up_axis: auto}
  noise: {gaussian: [], laplace: [], reestimate_normals: true}  # the noise study: config/full.yaml
synorim:  # SyNoRiM coarse registration: <= 6 min training per garment, <= 2 s/frame
  threads: 1
  n_basis: 24
  width: 48
  k: 12
  source_points: 512
  target_points: 512
  descriptor_steps: 4000  # the descriptors' matches limit the extrapolation sets
  basis_steps: 2400  # half of them restarted from the model's own result (bootstrap_prob)
  gt_align_prob: 0.3
  articulate_prob: 0.0  # no articulation augmentation: chosen on the validation frames (docs/coarse.md: 0.8 -> 14.97, 0.5 -> 14.25, 0.3 -> 14.00, 0.15 -> 13.70, 0 -> 13.56 mm)
  checkpoint_every: 100
  test_passes: 16  # averaged random scan subsets; chosen on the validation frames (docs/coarse.md: 4 -> 14.75, 8 -> 14.31, 16 -> 14.13, 32 -> 14.03 mm at twice the cost)
  test_iterations: 2  # chosen on the validation frames (tune/summary.md: 1 -> 15.2, 2 -> 15.1, 3 -> 16.1 mm)
registration:  # the paper's sampler (S = 50, tau = 20); the tau ablation (Table 3) is in config/full.yaml
  frames_per_job: 32  # one shard per variant and garment (12 + 20 test frames)
  # S = 50 and tau = 20 are the paper's; rho, final_repeats, final_rho_ratio, max_points
  # precision, final_correspondence_every, huber_coarse_mm, uncovered_weight and
  # unpicked_anchor_weight from the validation sweeps (docs/registration.md:
  # benchmarks/results/tune_demo/)
  defaults: {sample_steps: 50, tau: 20, rho: 0.3, final_repeats: 100, final_rho_ratio: 0.1,
             max_points: 24000, batch_frames: 8, precision: bf16, final_correspondence_every: 5,
             huber_coarse_mm: 30.0, uncovered_weight: 10.0, unpicked_anchor_weight: 3.0}
  variants:
    ours: {}
evaluation:  # every row of the paper's Table 2, plus the mean shape and ICP as references
  methods: [mean, icp, synorim, lap_reg, lap_precond, arap, 3dcoded, 3dcoded_opt, pca, vae, ours]
  figure_frames: 2
  floor_frames: 4  # test frames per split of the error floors (report)
tune:  # `snakemake tune`: one setting at a time around `ours`, validation frames only
  frames_per_split: 8
  registration:  # rounds 1-12 of docs/registration.md swept these around the base of their time
    rho: [0.15, 0.45, 0.6]
    rho_late: [0.1, 1.0]
    final_repeats: [40, 60]
    final_rho_ratio: [1.0, 0.3, 0.03]
    max_points: [4096, 16384]
    huber_coarse_mm: [10.0, 100.0, 300.0]
    tau: [0, 10, 15, 25]
    huber_p2p_mm: [1.0, 5.0]
    max_step_rms: [0.1, 0.5]
    uncovered_weight: [0.0, 3.0, 30.0]
    unpicked_anchor_weight: [0.0, 0.3, 1.0]
  coarse_iterations: [1, 2, 3, 4]
baselines:  # every Table-2 row; <= 6 min for both garments on 2 cores (docs/baselines.md)
  threads: 1
  # uncovered_*: the registration's pull of unpicked vertices, each refinement's weight chosen
  # on the validation frames as ours' was (benchmarks/results/tune_demo/round25.md)
  refine: {iterations: 200, lr: 1.0e-3, unit_mm: 1000.0, huber_mm: 2.0, correspondence_every: 10, scan_points: 8192, lambda_lap: 1000.0, lambda_precond: 10.0, lambda_arap: 1.0e-3,
           uncovered_lap: 3.0, uncovered_precond: 10.0, uncovered_arap: 1.0}
  pca: {variance: 0.95}
  vae: {channels: [16, 32, 64, 64], latent_channels: [8, 4], steps: 500, batch_size: 16, lr: 2.0e-3, kl_weight: 1.0e-3, checkpoint_every: 100, fit_iterations: 60, keypoint_iterations: 60, scan_points: 8192}
  coded: {latent: 256, encoder_width: 64, decoder_width: 128, input_points: 1024, decoder_vertices: 512, steps: 500, batch_size: 8, lr: 1.0e-3, checkpoint_every: 100, opt_iterations: 50, opt_points: 2048}
