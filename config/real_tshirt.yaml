# The real T-shirt (issue 19): its own 10,186-vertex template simulated on the mannequin
# fitted into it (source: simulate with template), then the demo's chain; the test set is
# the two real frames (test_frames): Procrustes-aligned to the simulated mean shape,
# scanned by the 7-view rig and registered by every Table-2 row (split `capture`); the
# simulated frames feed training and validation only. `snakemake noise` adds every row
# on the scans with 2 mm Gaussian noise. Walk-through: docs/real-data.md.
# Needs ../shared/data/patterned_tshirt/ (see its README.md); without it the dry run stops
# naming the missing file.
run: real_tshirt
seed: 0
mlflow:
  tracking_uri: null  # null: $MLFLOW_TRACKING_URI, else sqlite:///results/real_tshirt/mlflow.db
garments:
  # the path is relative to the working directory, the repository root (as user_scans)
  real_tshirt: {source: simulate, template: ../shared/data/patterned_tshirt/template.obj, pattern: tshirt1,
                test_frames: real_tshirt_capture}
  # the real tracked frame 4046 and the skinned frame 4396, in the template's vertex order;
  # only real_tshirt's test set (nothing is trained on it)
  real_tshirt_capture: {source: ingest, frames: ../shared/data/patterned_tshirt, files: "frame_*.ply",
                        template: ../shared/data/patterned_tshirt/template.obj}
# The template's 10,186 vertices, measured on 2 shared cores: ~2 min to fit the mannequin
# and build the MuJoCo model (its bending), then 0.16 s per step: 0.62 s per frame at
# dt 10 ms (1.6 s at 4 ms, same quality checks passed): 8 clips x 40 frames in ~6 min.
simulation:
  subjects: [subject_00]
  clips:
    tshirt: [arm_swing, arm_raise, torso_twist, torso_bend, reach, walk]
  frames_per_clip: 40
  fps: 25.0
  dt: 0.01
  settle_s: 1.0
normalize:
  tol_mm: 1.0e-4
  max_iter: 100
# The map resolution from the UV round trip |Ψ(Φ(V)) - V| on 80 frames simulated from this
# template with this simulation block (clips arm_raise and arms_crossed_overhead only), never
# on the real frames, the test set (mean mm; benchmarks/uv_real_resolution.py, its results
# in benchmarks/results/uv_real_resolution.md): auto applies no refinement below 2 pixels a
# wedge: 64: 0.91, 96: 0.60, 128: 0.44; smooth: 64: 0.57, 96: 0.22, 128: 0.0023 (2-7 s
# build). 128 with smooth is the only one within 0.1 mm; it costs the prior (and the VAE)
# about 3x their 64x64 training (800 steps: 378 CPU-s at 64, 17 CPU-min here).
uv:
  resolution: 128
  dilation: 2.0
  refine: smooth
  fit_box: true  # stretch the UV charts over the map: 1.33 pixels per wedge at 128x128
  previews: 8
  threads: 1
prior:  # slim 1M-parameter U-Net (128x128 maps), batch 16; recipe from the validation study (docs/prior.md)
  block_out_channels: [16, 32, 64, 64]
  layers_per_block: 1
  norm_num_groups: 8
  loss_weighting: min_snr  # the paper's epsilon-prediction, min-SNR-5 weighted
  cpu_bf16: true  # bf16 autocast where the CPU has it
  # twice the demo's steps, chosen on this garment's validation frames (docs/real-data.md,
  # "Choosing the settings", round 2)
  steps: 1600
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
  # the test set is the real frames (split capture): the simulated frames' interpolation and
  # extrapolation positions are training frames; validation as in the demo
  stride: 20
  offset: 0
  extrapolation_clips: []  # besides frames flagged 'extrapolation' by the simulator
  extrapolation_stride: 2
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
  noise: {gaussian: [2.0], laplace: [], reestimate_normals: true}  # the smoke run's: `snakemake noise`
synorim:  # SyNoRiM coarse registration: 7.5-8.5 min training (measured twice), ~1.5 s/frame here
  threads: 1
  n_basis: 24
  width: 48
  k: 12
  source_points: 512
  target_points: 512
  # twice the demo's steps, chosen on this garment's validation frames (docs/real-data.md, round 2)
  descriptor_steps: 8000  # the descriptors' matches limit the extrapolation sets
  basis_steps: 4800  # half of them restarted from the model's own result (bootstrap_prob)
  gt_align_prob: 0.3
  articulate_prob: 0.0  # no articulation augmentation: chosen on this garment's validation frames (round 6, docs/real-data.md: 0.5 -> 16.27, 0 -> 15.35 mm)
  checkpoint_every: 100
  test_passes: 16  # averaged random scan subsets; chosen on validation (docs/coarse.md: 4 -> 16.81, 8 -> 16.44, 16 -> 16.26 mm)
  test_iterations: 2  # the demo's choice; on this garment's validation frames too (docs/real-data.md)
registration:  # the paper's sampler (S = 50); tau and rho chosen on this garment's validation frames
  frames_per_job: 32  # one shard per variant: the 2 real test frames
  # S = 50 is the paper's; final_rho_ratio, max_points, precision and
  # final_correspondence_every from the demo's validation sweeps (docs/registration.md).
  # tau, rho, final_repeats and huber_coarse_mm from this garment's own validation frames,
  # with the prior and SyNoRiM above: tau 20 (the paper's), rho 0.15 (round 2), 40 final
  # repeats and a 3 mm coarse Huber width (round 3), uncovered_weight 30 (round 5); the
  # curves in docs/real-data.md, "Choosing the settings"
  defaults: {sample_steps: 50, tau: 20, rho: 0.15, final_repeats: 40, final_rho_ratio: 0.1,
             max_points: 24000, batch_frames: 8, precision: bf16, final_correspondence_every: 5,
             huber_coarse_mm: 3.0, uncovered_weight: 30.0}
  variants:
    ours: {}
evaluation:  # every row of the paper's Table 2, plus the mean shape and ICP as references
  methods: [mean, icp, synorim, lap_reg, lap_precond, arap, 3dcoded, 3dcoded_opt, pca, vae, ours]
  figure_frames: 2
  floor_frames: 4  # test frames per split of the error floors (report)
experiments:  # `snakemake noise`: every Table-2 row on the clean and the noisy real frames
  noise: [synorim, lap_reg, lap_precond, arap, 3dcoded, 3dcoded_opt, pca, vae, ours]
tune:  # `snakemake tune`: one setting at a time around `ours`, validation frames only
  frames_per_split: 8
  registration:  # the demo's rounds 1-5 (docs/registration.md) and this garment's rounds 1-3 (docs/real-data.md)
    tau: [0, 5, 10, 30]
    rho: [0.1, 0.3, 0.6]
    rho_late: [0.1, 1.0]
    final_repeats: [20, 30, 100]
    final_rho_ratio: [1.0, 0.3, 0.03]
    max_points: [4096, 16384]
    huber_coarse_mm: [10.0, 30.0]
    max_step_rms: [0.5]
    samples: [2]
    uncovered_weight: [0.0, 10.0]
  coarse_iterations: [1, 2, 3, 4]
baselines:  # every Table-2 row; <= 6 min for both garments on 2 cores (docs/baselines.md)
  threads: 1
  # uncovered_*: each refinement's weight of the registration's pull on the vertices no scan
  # point picks, chosen on this garment's validation frames as ours' was (round 5,
  # benchmarks/results/tune_real_tshirt/round5.md; ARAP: 0, every weight was worse)
  refine: {iterations: 200, lr: 1.0e-3, unit_mm: 1000.0, huber_mm: 2.0, correspondence_every: 10, scan_points: 8192, lambda_lap: 1000.0, lambda_precond: 10.0, lambda_arap: 1.0e-3,
           uncovered_lap: 100.0, uncovered_precond: 30.0, uncovered_arap: 0.0}
  pca: {variance: 0.95}
  vae: {channels: [16, 32, 64, 64], latent_channels: [8, 4], steps: 500, batch_size: 16, lr: 2.0e-3, kl_weight: 1.0e-3, checkpoint_every: 100, fit_iterations: 60, keypoint_iterations: 60, scan_points: 8192}
  coded: {latent: 256, encoder_width: 64, decoder_width: 128, input_points: 1024, decoder_vertices: 512, steps: 500, batch_size: 8, lr: 1.0e-3, checkpoint_every: 100, opt_iterations: 50, opt_points: 2048}
