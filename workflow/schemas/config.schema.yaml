$schema: "https://json-schema.org/draft/2020-12/schema"
description: >-
  clothreg workflow configuration. Each stage has its own top-level block; unknown
  keys are refused everywhere.
type: object
additionalProperties: false
required: [run, garments]
properties:
  run:
    type: string
    pattern: "^[A-Za-z0-9_-]+$"
    description: name of this run; everything it makes goes under results/<run>/ and reports/<run>/
  seed:
    type: integer
    minimum: 0
    default: 0
    description: base seed of every random choice (simulation, noise, sub-sampling, training)
  mlflow:
    type: object
    additionalProperties: false
    default: {}
    properties:
      tracking_uri:
        type: [string, "null"]
        default: null
        description: MLflow tracking URI; null = $MLFLOW_TRACKING_URI or sqlite:///results/<run>/mlflow.db
      live:
        type: boolean
        default: false
        description: >-
          true: every job writes its run into the store as it goes (training curves
          visible while they train; each job pays ~6 s opening the store); false: jobs
          spool their runs to results/<run>/mlflow_spool/ and the workflow's end writes
          them all at once (`clothreg flush-tracking` does it by hand)
  garments:
    type: object
    minProperties: 1
    description: >-
      garments of this run, by name; a garment named by another's test_frames is only
      that garment's test set
    propertyNames:
      pattern: "^[A-Za-z0-9_]+$"
    additionalProperties:
      $ref: "#/$defs/garment"
  simulation:
    type: object
    description: the embedded default dataset, simulated with MuJoCo (garments with source simulate)
    additionalProperties: false
    default: {}
    properties:
      resolution:
        type: integer
        minimum: 100
        default: 1600
        description: target number of garment vertices (the sewn mesh gets about this many)
      subjects:
        type: array
        uniqueItems: true
        minItems: 1
        items: {enum: [subject_00, subject_01, subject_02, subject_03, subject_04]}
        default: [subject_00]
        description: mannequins (height and girth differ); the template is the rest shape on the first
      clips:
        description: >-
          ordinary motion clips, played on every subject; a list for every garment, or a
          mapping {tshirt: [...], skirt: [...]}; null = all ordinary clips
        default: null
        oneOf:
          - type: "null"
          - {type: array, minItems: 1, uniqueItems: true, items: {$ref: "#/$defs/clip"}}
          - type: object
            additionalProperties: false
            properties:
              tshirt: {type: array, minItems: 1, uniqueItems: true, items: {$ref: "#/$defs/clip"}}
              skirt: {type: array, minItems: 1, uniqueItems: true, items: {$ref: "#/$defs/clip"}}
      extrapolation_clip:
        type: object
        additionalProperties: false
        default: {}
        description: the rare clip of each garment kind (frames marked extrapolation); null = none
        properties:
          tshirt:
            anyOf: [{$ref: "#/$defs/clip"}, {type: "null"}]
            default: arms_crossed_overhead
          skirt:
            anyOf: [{$ref: "#/$defs/clip"}, {type: "null"}]
            default: high_kick
      validation_clip:
        type: object
        additionalProperties: false
        default: {}
        description: >-
          a second rare clip of each garment kind (frames marked validation), the
          extrapolation validation set on which settings are chosen; null = none
        properties:
          tshirt:
            anyOf: [{$ref: "#/$defs/clip"}, {type: "null"}]
            default: arms_diagonal_overhead
          skirt:
            anyOf: [{$ref: "#/$defs/clip"}, {type: "null"}]
            default: high_knee
      frames_per_clip:
        type: integer
        minimum: 2
        default: 40
        description: frames recorded per clip and subject (clip duration = frames_per_clip / fps)
      fps:
        type: number
        exclusiveMinimum: 0
        default: 25.0
        description: capture frame rate (frames per second of simulated time)
      dt:
        type: number
        exclusiveMinimum: 0
        maximum: 0.01
        default: 0.004
        description: simulation time step in seconds (discrete integrator; 4 ms is stable)
      settle_s:
        type: number
        minimum: 0.1
        default: 1.0
        description: seconds to let the dressed garment settle (and move to the base pose)
      solver_iterations:
        type: integer
        minimum: 1
        default: 8
        description: MuJoCo constraint solver (CG) iterations per step
      amplitude_jitter:
        type: number
        minimum: 0
        maximum: 0.5
        default: 0.1
        description: each clip's amplitude is scaled by 1 ± this (seeded), so subjects move differently
      threads:
        type: integer
        minimum: 1
        maximum: 1
        default: 1
        description: threads of one simulation; MuJoCo steps on one thread (deterministic), so 1
      materials:
        type: object
        default: {}
        description: per-pattern overrides of the cloth material (defaults in clothreg.sim.simulate)
        propertyNames: {enum: [tshirt1, tshirt2, skirt1, skirt2]}
        additionalProperties:
          type: object
          additionalProperties: false
          properties:
            young: {type: number, exclusiveMinimum: 0, description: Young's modulus (Pa)}
            poisson: {type: number, minimum: 0, maximum: 0.49}
            thickness: {type: number, exclusiveMinimum: 0, description: shell thickness (m)}
            density: {type: number, exclusiveMinimum: 0, description: areal density (kg/m^2)}
            damping: {type: number, minimum: 0, description: elasticity damping (s)}
            edge_damping: {type: number, minimum: 0}
            friction: {type: number, minimum: 0}
  normalize:
    type: object
    description: Procrustes normalisation of every frame to the mean shape
    additionalProperties: false
    default: {}
    properties:
      tol_mm:
        type: number
        exclusiveMinimum: 0
        default: 1.0e-4
        description: stop when no vertex of the mean moves more than this between iterations
      max_iter:
        type: integer
        minimum: 1
        default: 100
  splits:
    type: object
    description: train / interpolation / extrapolation split of every garment's frames (paper, supp. "Dataset")
    additionalProperties: false
    default: {}
    properties:
      stride:
        type: integer
        minimum: 1
        default: 20
        description: every stride-th ordinary frame (in frame order) is an interpolation frame
      offset:
        type: integer
        minimum: 0
        default: 0
        description: position of the first interpolation frame among the ordinary frames (< stride)
      extrapolation_clips:
        type: array
        uniqueItems: true
        items: {type: string}
        default: []
        description: clips of the extrapolation set, besides frames flagged 'extrapolation' in frames.parquet
      extrapolation_stride:
        type: integer
        minimum: 1
        default: 1
        description: >-
          every n-th frame of the rare test clip(s) is an extrapolation test frame; the
          others are 'unused' (in no set, trained on by nothing)
      validation_offset:
        anyOf: [{type: integer, minimum: -1}, {type: "null"}]
        default: -1
        description: >-
          position of the first interpolation validation frame among the ordinary frames
          (< stride, != offset); -1 = half a stride after offset; null = none. Validation
          frames are held out of every training and are where settings are chosen
      validation_clips:
        type: array
        uniqueItems: true
        items: {type: string}
        default: []
        description: clips of the extrapolation validation set, besides frames flagged 'validation' in frames.parquet
      subjects:
        type: array
        uniqueItems: true
        items: {type: string}
        description: >-
          subjects whose frames make the sets above (the paper's Table 2: one); the other
          subjects' frames are 'unused' there and serve the cross-subject study only.
          Absent or empty = every subject (no default here: the splits' settings of a run
          that does not name it stay as they were, so its results stay valid)
  scans:
    type: object
    description: >-
      synthetic partial scans: seven depth images (pyrender) fused into P points with normals
      (open3d), in the normalised frame, mm; noisy variants for the robustness experiment
    additionalProperties: false
    default: {}
    properties:
      backend:
        enum: [osmesa, egl]
        default: osmesa
        description: headless OpenGL platform of pyrender (osmesa = CPU, egl = GPU nodes)
      points:
        type: integer
        minimum: 1
        default: 24000
        description: points per scan (P), after voxel down-sampling and random sub-sampling
      voxel_mm:
        type: number
        minimum: 0
        default: 3.0
        description: voxel size of the fusion's down-sampling (0 = none)
      normals:
        enum: [image, knn]
        default: image
        description: >-
          normals from each depth image (open3d normal maps, fast) or open3d's k-nearest-neighbour
          estimate on the fused cloud; either way oriented toward the camera that saw the point
      normal_neighbours:
        type: integer
        minimum: 3
        default: 12
        description: nearest neighbours of open3d's knn normal estimation (normals = knn, noisy variants)
      train_frames:
        type: integer
        minimum: 0
        default: 200
        description: training frames scanned for the coarse-registration training, evenly spread (0 = all)
      validation_frames:
        type: integer
        minimum: 0
        default: 0
        description: >-
          validation frames scanned per validation split, evenly spread (0 = all); the tune
          target reads these
      quality_every:
        type: integer
        minimum: 0
        default: 10
        description: measure coverage and accuracy of every N-th scan (quality.parquet; 0 = never)
      up_axis_by_garment:
        type: object
        default: {}
        additionalProperties: {type: string, pattern: "^(auto|[+-]?[xyz])$"}
        description: per-garment up axis, overriding rig.up_axis
      rig:
        type: object
        additionalProperties: false
        default: {}
        description: the camera rig around the normalised mean shape
        properties:
          side_cameras:
            type: integer
            minimum: 0
            default: 6
            description: cameras evenly around the garment
          top_cameras:
            type: integer
            minimum: 0
            maximum: 1
            default: 1
            description: a camera above the garment, looking down
          distance_mm:
            type: number
            exclusiveMinimum: 0
            default: 1500.0
            description: distance of every camera to the centre of the mean shape's bounding box
          elevation_deg:
            type: number
            default: 0.0
            description: elevation of the side cameras (0 = mid height)
          azimuth_offset_deg:
            type: number
            default: 0.0
            description: azimuth of the first side camera
          width:
            type: integer
            minimum: 1
            default: 256
            description: image width, pixels
          height:
            type: integer
            minimum: 1
            default: 256
            description: image height, pixels
          fx:
            type: number
            exclusiveMinimum: 0
            default: 300.0
            description: focal length along x, pixels (principal point at the image centre)
          fy:
            type: number
            exclusiveMinimum: 0
            default: 300.0
            description: focal length along y, pixels
          up_axis:
            type: string
            pattern: "^(auto|[+-]?[xyz])$"
            default: auto
            description: up axis of the normalised frame; auto = the dataset's meta.json 'up_axis', else z
      noise:
        type: object
        additionalProperties: false
        default: {}
        description: noisy variants of every test scan set (scans/<garment>/test_<kind>_<level>.npz)
        properties:
          gaussian:
            type: array
            uniqueItems: true
            items: {type: number, exclusiveMinimum: 0}
            default: []
            description: standard deviations sigma (mm) of Gaussian noise on point positions
          laplace:
            type: array
            uniqueItems: true
            items: {type: number, exclusiveMinimum: 0}
            default: []
            description: scales b (mm) of Laplace noise on point positions
          reestimate_normals:
            type: boolean
            default: true
            description: re-estimate normals from the noisy points (oriented like the clean ones)
  uv:
    type: object
    description: >-
      UV displacement maps (paper Sec. 3.1): the layout (Φ, Ψ, mask, per-channel scale)
      of each garment's mean shape and its training frames baked into R x R maps
    additionalProperties: false
    default: {}
    properties:
      resolution:
        type: integer
        minimum: 8
        default: 64
        description: map size R (smoke 32, demo 64, full 128, paper 256)
      dilation:
        type: number
        minimum: 1.5
        default: 2.0
        description: >-
          pixels beyond the chart borders that are filled with the nearest triangle's value,
          so every wedge's bilinear footprint reads baked pixels
      refine:
        enum: [none, exact, lsq, smooth, auto]
        default: auto
        description: >-
          none = plain barycentric bake; exact = the smallest correction of the bake after
          which every wedge reads its vertex exactly (exact round trip and seams, idempotent
          stitch); lsq = the same with a ridge (least-squares compromise at coarse R);
          smooth = least squares with a smoothness regulariser on the correction (near
          exact below 4 pixels a wedge, for large meshes); auto = exact when there are
          >= 4 baked pixels per wedge, else lsq at >= 0.75 for up to 6000 wedges, smooth at
          >= 2 for more, else none
      fit_box:
        type: boolean
        default: false
        description: >-
          stretch the UVs' bounding box to fill the map before baking (more pixels per wedge
          when the template's UVs leave much of the square empty); off by default because
          diagnostics that sample maps at the template's own UVs (prior-quality seam gaps)
          must then use the layout's wedge sampler
      previews:
        type: integer
        minimum: 1
        default: 8
        description: training maps shown in previews/maps.png (rule preview_uv)
      threads:
        type: integer
        minimum: 1
        default: 1
        description: torch CPU threads of the bake
  prior:
    type: object
    description: >-
      diffusion shape prior (paper Sec. 3.2, 4.1): a DDPM over the UV displacement maps,
      diffusers' UNet2DModel, AdamW, EMA, masked loss; DDIM sampling with seam stitching
    additionalProperties: false
    default: {}
    properties:
      block_out_channels:
        type: array
        items: {type: integer, minimum: 1}
        minItems: 1
        default: [16, 32, 64, 64]
        description: U-Net channels per resolution level (one down/up block each)
      layers_per_block:
        type: integer
        minimum: 1
        default: 1
        description: ResNet layers per U-Net block
      attention_levels:
        type: array
        uniqueItems: true
        items: {type: integer, minimum: 0}
        default: []
        description: indices of the levels whose blocks have self-attention (0 = full resolution)
      mid_attention:
        type: boolean
        default: false
        description: self-attention in the U-Net's middle block
      attention_head_dim:
        type: integer
        minimum: 1
        default: 8
        description: channels per attention head
      norm_num_groups:
        type: integer
        minimum: 1
        default: 8
        description: GroupNorm groups (must divide every block_out_channels entry)
      dropout:
        type: number
        minimum: 0
        maximum: 1
        default: 0.0
        description: dropout in the ResNet blocks
      patch_size:
        type: integer
        minimum: 1
        default: 1
        description: >-
          the U-Net runs on the map's patch_size x patch_size pixel blocks stacked as
          channels (space to depth, 3 p² channels at resolution / p): about p² less compute
          per training and guided step; the diffusion is still over every pixel of the map.
          1 = the paper's network on the map itself
      prediction:
        enum: [epsilon, sample, v_prediction]
        default: epsilon
        description: >-
          what the network predicts; epsilon = the paper's noise prediction, sample = x0
          (the supplementary's ablation), v_prediction = the velocity √ᾱ ε − √(1−ᾱ) x0
      loss_weighting:
        enum: [none, min_snr]
        default: none
        description: >-
          per-timestep loss weights; none = the paper's plain loss, min_snr = min(SNR, γ)
          weighting of the implied x0 error (Hang et al. 2023)
      snr_gamma:
        type: number
        exclusiveMinimum: 0
        default: 5.0
        description: γ of the min-SNR weighting
      train_timesteps:
        type: integer
        minimum: 2
        default: 1000
        description: diffusion steps T
      beta_start:
        type: number
        exclusiveMinimum: 0
        default: 1.0e-4
        description: first beta of the linear variance schedule
      beta_end:
        type: number
        exclusiveMinimum: 0
        exclusiveMaximum: 1
        default: 0.02
        description: last beta of the linear variance schedule
      steps:
        type: integer
        minimum: 1
        default: 2000
        description: training iterations (the paper trains 100k)
      batch_size:
        type: integer
        minimum: 1
        default: 16
        description: maps per training step
      lr:
        type: number
        exclusiveMinimum: 0
        default: 1.0e-3
        description: peak AdamW learning rate
      lr_warmup:
        type: integer
        minimum: 0
        default: 100
        description: linear warm-up steps, then cosine decay
      lr_min_ratio:
        type: number
        minimum: 0
        maximum: 1
        default: 0.1
        description: learning rate at the last step, as a fraction of lr
      weight_decay:
        type: number
        minimum: 0
        default: 0.0
        description: AdamW weight decay
      grad_clip:
        type: number
        minimum: 0
        default: 1.0
        description: gradient-norm clipping (0 = off)
      ema_decay:
        type: number
        minimum: 0
        exclusiveMaximum: 1
        default: 0.999
        description: maximum EMA decay (diffusers EMAModel warms up towards it); the EMA weights are saved
      amp:
        type: boolean
        default: true
        description: mixed precision (bf16, else fp16 with a grad scaler) on CUDA; ignored on CPU
      cpu_bf16:
        type: boolean
        default: false
        description: >-
          bf16 autocast of prior training on CPUs with native bf16 (AVX512-BF16 or AMX;
          fp32 elsewhere): about 1.6x faster steps of the demo U-Net; weights and the
          optimiser stay fp32
      checkpoint_every:
        type: integer
        minimum: 1
        default: 200
        description: steps between resumable checkpoints (models/<garment>/prior/checkpoints/last.pt)
      log_every:
        type: integer
        minimum: 1
        default: 10
        description: steps between MLflow loss points (mean over the window)
      threads:
        type: integer
        minimum: 1
        default: 1
        description: CPU threads per training job (Snakemake threads and torch.set_num_threads)
      device:
        type: string
        pattern: "^(auto|cpu|mps|cuda(:[0-9]+)?)$"
        default: auto
        description: torch device of training and sampling (auto = cuda when available)
      sample_steps:
        type: integer
        minimum: 1
        default: 50
        description: DDIM steps S of the reverse process
      eta:
        type: number
        minimum: 0
        maximum: 1
        default: 0.0
        description: DDIM eta (0 = deterministic, 1 = DDPM's variance)
      stitch:
        type: boolean
        default: true
        description: seam stitching Φ(Ψ(x)) after every DDIM step
      grid_samples:
        type: integer
        minimum: 1
        default: 8
        description: samples in the grid that train_prior renders (samples.png)
      quality_samples:
        type: integer
        minimum: 1
        default: 16
        description: samples of the prior-quality report (each drawn with and without stitching)
  registration:
    type: object
    description: >-
      registration by multi-stage manifold guidance of the prior (paper Sec. 3.3): guided
      DDIM over the test frames, in per-frame shards
    additionalProperties: false
    default: {}
    properties:
      frames_per_job:
        type: integer
        minimum: 1
        default: 16
        description: test frames per registration job (shard)
      threads:
        type: integer
        minimum: 1
        default: 1
        description: torch threads of one registration job
      defaults:
        $ref: "#/$defs/registration_variant"
        default: {}
        description: settings shared by every variant (a variant's own keys win)
      variants:
        type: object
        default: {ours: {}}
        description: >-
          named variants of the method, each a method row of the tables (e.g. ours,
          ours_tau50 for the tau ablation, ours_kp50 for sparse keypoints)
        propertyNames:
          pattern: "^[A-Za-z0-9_]+$"
        additionalProperties:
          $ref: "#/$defs/registration_variant"
  fit_rule:
    type: object
    description: >-
      the failed-fit rule of register_scans (your `user_scans`; `clothreg register
      --fit-rule`): a fit fails with fewer than min_within of the scan points within 5 mm
      of the mesh, a point-to-plane RMS over max_rms_mm, or a scan not extent_ratio times
      the mesh's size. A noisy scanner lowers min_within (docs/registration.md, "Noisy
      scans"). The benchmark's rows are judged by the default rule against their clean
      scans, whatever this says.
    default: {}
    additionalProperties: false
    properties:
      min_within: {type: number, minimum: 0, maximum: 1, default: 0.7}
      max_rms_mm: {type: number, exclusiveMinimum: 0, default: 8.0}
      extent_ratio:
        type: array
        uniqueItems: true
        minItems: 2
        maxItems: 2
        items: {type: number, exclusiveMinimum: 0}
        default: [0.75, 1.33]
  user_scans:
    type: object
    description: >-
      your own scans to register with a garment's bundle (bundles/<garment>.clothreg):
      garment -> a folder of PLY/PCD/XYZ scans in mm, registered in natural file order in
      shards of registration.frames_per_job (rule register_scans; the table lands in
      user_scans/<garment>/frames.parquet). Not the `scans` block, which configures the
      simulated scanner. The garment must be one of `garments`.
    default: {}
    propertyNames:
      pattern: "^[A-Za-z0-9_]+$"
    additionalProperties:
      type: string
      minLength: 1
      pattern: "\\S"
      description: folder of the garment's scans
  evaluation:
    type: object
    description: metrics (E_v, E_pt, E_ps; paper Sec. 4.1), the summary table and the report
    additionalProperties: false
    default: {}
    properties:
      methods:
        type: array
        items: {type: string}
        minItems: 1
        default: [synorim, ours]
        description: >-
          rows of the summary table, in order: coarse methods (mean, icp, synorim),
          registration variants, baselines
      figure_frames:
        type: integer
        minimum: 0
        default: 2
        description: frames per split and garment shown as error-coloured renders in the report
      floor_frames:
        type: integer
        minimum: 0
        default: 8
        description: >-
          test frames per split and garment (evenly spread; 0 = all) of the error floors
          (UV round trip, GT-guided prior, coarse targets, nearest training frame)
      floor_method:
        type: string
        default: ours
        description: the registration variant whose settings the prior floor uses, shown beside the floors
  tune:
    type: object
    description: >-
      the `tune` target: sweeps of settings on the validation frames only (never the test
      sets); the curves that the config's settings are read from
    additionalProperties: false
    default: {}
    properties:
      in_all:
        type: boolean
        default: false
        description: >-
          build the tune target with the default target too (the smoke config, so that CI
          runs its wiring); otherwise run it as `snakemake tune`
      frames_per_split:
        type: integer
        minimum: 0
        default: 8
        description: validation frames per split and garment (evenly spread; 0 = all)
      registration:
        type: object
        default: {rho: [0.1, 0.3, 1.0], final_repeats: [0, 5, 10]}
        description: >-
          registration setting -> values, each varied alone around the variant
          `evaluation.floor_method` (ours)
        additionalProperties: {type: array, minItems: 1, uniqueItems: true}
      coarse_iterations:
        type: array
        uniqueItems: true
        items: {type: integer, minimum: 1}
        default: [1, 2, 3, 4]
        description: SyNoRiM test_iterations evaluated on the validation frames
  synorim:
    type: object
    description: >-
      coarse registration: pairwise SyNoRiM (learned bases + Huber-robust functional maps)
      between the mean template and a scan, and the simple baselines (mean shape, rigid ICP
      + nearest-point snapping); paper Sec. 3.3 and 4.1
    additionalProperties: false
    default: {}
    properties:
      threads:
        type: integer
        minimum: 1
        default: 2
        description: torch threads of a training or inference job
      device:
        type: string
        pattern: "^(auto|cpu|mps|cuda(:[0-9]+)?)$"
        default: auto
        description: torch device of SyNoRiM's training and inference (auto = cuda when available)
      n_basis:
        type: integer
        minimum: 2
        default: 24
        description: M, number of learned basis functions per point
      descriptor_dim:
        type: integer
        minimum: 4
        default: 32
        description: dimension of the learned point descriptors
      width:
        type: integer
        minimum: 4
        default: 32
        description: channels of each EdgeConv layer of the three point networks
      layers:
        type: integer
        minimum: 1
        default: 3
        description: EdgeConv layers per network
      k:
        type: integer
        minimum: 2
        default: 12
        description: neighbours of the kNN graph of every point set
      source_points:
        type: integer
        minimum: 64
        default: 512
        description: template vertices sub-sampled per training step (and per inference chunk)
      target_points:
        type: integer
        minimum: 100
        default: 512
        description: scan points sub-sampled per training step and per inference
      irls_iterations:
        type: integer
        minimum: 0
        default: 3
        description: Huber IRLS re-weightings of the functional-map least squares
      huber_k:
        type: number
        exclusiveMinimum: 0
        default: 1.5
        description: Huber threshold as a multiple of the median functional-map residual
      descriptor_steps:
        type: integer
        minimum: 0
        default: 150
        description: stage 1 steps (descriptor network, InfoNCE on ground-truth matches)
      basis_steps:
        type: integer
        minimum: 0
        default: 300
        description: stage 2 steps (basis and refinement networks, flow loss)
      lr:
        type: number
        exclusiveMinimum: 0
        default: 1.0e-3
        description: Adam learning rate (cosine decay within each stage)
      gt_align_prob:
        type: number
        minimum: 0
        maximum: 1
        default: 0.5
        description: probability that a stage-2 step fits the map on ground-truth matches
      checkpoint_every:
        type: integer
        minimum: 1
        default: 100
        description: steps between resumable training checkpoints (checkpoints/last.pt)
      augment_deg:
        type: number
        minimum: 0
        default: 0.0
        description: >-
          largest random rotation (degrees) applied to a training scan and its registered
          frame together (the template stays put); more global motion than the training set
      articulate_prob:
        type: number
        minimum: 0
        maximum: 1
        default: 0.5
        description: >-
          share of training pairs bent by random hinges (a training scan and its registered
          frame together, clothreg.coarse.augment): parts turned farther than the training
          poses turn them, as in the extrapolation poses
      articulate_bends:
        type: integer
        minimum: 1
        default: 1
        description: successive random hinges per bent training pair
      articulate_deg:
        type: number
        minimum: 0
        default: 90.0
        description: largest hinge angle (degrees) of the articulation augmentation
      articulate_softness:
        type: number
        exclusiveMinimum: 0
        default: 40.0
        description: >-
          width (mm) of the smooth step across a hinge's cutting plane on the template;
          smaller tears the cloth, larger bends it over a longer stretch
      bootstrap_prob:
        type: number
        minimum: 0
        maximum: 1
        default: 0.5
        description: >-
          share of basis-stage training pairs restarted from the model's own registration
          of them, as the test iterations after the first start from the previous one's
          result
      test_passes:
        type: integer
        minimum: 1
        default: 4
        description: >-
          inference passes averaged per scan, each with another random scan subset and
          template partition (test-time ensembling)
      test_iterations:
        type: integer
        minimum: 1
        default: 3
        description: >-
          registrations per scan, each after the first starting from the template warped
          to the previous one's targets (parts far from the template, such as sleeves
          overhead, are reached in two moves)
      icp_iterations:
        type: integer
        minimum: 1
        default: 30
        description: iterations of the rigid ICP baseline
      icp_trim:
        type: number
        exclusiveMinimum: 0
        maximum: 1
        default: 0.9
        description: fraction of closest pairs each ICP iteration keeps (scans are partial)
      absolute_positions:
        type: boolean
        default: true
        description: >-
          descriptor and basis nets see positions in the normalised frame (true) or only as
          offsets between neighbours (false, translation invariant; worse on our data)
      dilation:
        type: integer
        minimum: 1
        default: 1
        description: layer l of each network links every (dilation^l)-th of k*dilation^l neighbours
  baselines:
    type: object
    description: >-
      the baselines of the paper's Table 2 (SyNoRiM + Laplacian / Laplacian-preconditioned /
      ARAP refinement, PCA, compositional VAE, 3D-CODED and 3D-CODED opt.) and the
      sparse-keypoint variants of Table 4 (pca_kp<N>, vae_kp<N>); list them in
      evaluation.methods. Settings of supplementary "SyNoRiM refinement"
    additionalProperties: false
    default: {}
    properties:
      threads:
        type: integer
        minimum: 1
        default: 1
        description: torch CPU threads of every baseline job
      device:
        type: string
        pattern: "^(auto|cpu|mps|cuda(:[0-9]+)?)$"
        default: auto
        description: >-
          torch device of the refinements, the VAE and 3D-CODED, their training and fits
          (auto = cuda when available)
      refine:
        type: object
        description: point-to-plane refinement of SyNoRiM's result (lap_reg, lap_precond, arap)
        additionalProperties: false
        default: {}
        properties:
          iterations: {type: integer, minimum: 0, default: 200, description: "Adam (AdamUniform for lap_precond) iterations (paper: 200)"}
          lr: {type: number, exclusiveMinimum: 0, default: 1.0e-3, description: "step size in optimisation units (paper: 1e-3)"}
          unit_mm: {type: number, exclusiveMinimum: 0, default: 1000.0, description: "mm per optimisation unit: 1000 = metres, so a 1e-3 step moves a vertex ~1 mm"}
          huber_mm: {type: number, exclusiveMinimum: 0, default: 2.0, description: Huber delta of the point-to-plane term (mm)}
          correspondence_every: {type: integer, minimum: 1, default: 10, description: "iterations between nearest-vertex (and ARAP rotation) updates"}
          scan_points: {type: integer, minimum: 0, default: 8192, description: "scan points per frame (fixed random subset; 0 = all)"}
          lambda_lap: {type: number, minimum: 0, default: 1000.0, description: "Laplacian regularisation weight (paper: 1e3)"}
          lambda_precond: {type: number, minimum: 0, default: 10.0, description: "lambda of (I + lambda L), Nicolet et al. 2021 Eq. 14 (paper: 10)"}
          lambda_arap: {type: number, minimum: 0, default: 1.0e-3, description: "ARAP regularisation weight (paper: 1e-3)"}
          uncovered_lap: {type: number, minimum: 0, default: 0.0, description: "lap_reg's weight of the registration's pull on the vertices no scan point picks, towards their nearest scan point's tangent plane (0 = the paper's point-to-plane term alone)"}
          uncovered_precond: {type: number, minimum: 0, default: 0.0, description: "the same weight for lap_precond"}
          uncovered_arap: {type: number, minimum: 0, default: 0.0, description: "the same weight for arap"}
      pca:
        type: object
        description: PCA of per-vertex displacements from the mean shape
        additionalProperties: false
        default: {}
        properties:
          variance: {type: number, exclusiveMinimum: 0, maximum: 1, default: 0.95, description: "explained variance the kept components reach (paper: 0.95)"}
      vae:
        type: object
        description: compositional (hierarchical convolutional) VAE on the UV displacement maps (Bagautdinov et al. 2018)
        additionalProperties: false
        default: {}
        properties:
          channels: {type: array, items: {type: integer, minimum: 1}, minItems: 1, default: [16, 32, 64, 64], description: "encoder channels per level (each halves the resolution; uv.resolution must divide by 2^levels)"}
          latent_channels: {type: array, items: {type: integer, minimum: 1}, minItems: 1, default: [8, 4], description: "channels of the spatial codes at the deepest levels, coarsest first"}
          groups: {type: integer, minimum: 1, default: 8, description: GroupNorm groups}
          steps: {type: integer, minimum: 1, default: 600, description: training steps}
          batch_size: {type: integer, minimum: 1, default: 16}
          lr: {type: number, exclusiveMinimum: 0, default: 2.0e-3, description: Adam learning rate}
          kl_weight: {type: number, minimum: 0, default: 1.0e-3, description: weight of the KL term (per latent element) against the masked MSE}
          checkpoint_every: {type: integer, minimum: 1, default: 100}
          log_every: {type: integer, minimum: 1, default: 10}
          fit_iterations: {type: integer, minimum: 0, default: 100, description: test-time Adam iterations on the codes for the point-to-plane distance}
          fit_lr: {type: number, exclusiveMinimum: 0, default: 1.0e-2}
          keypoint_iterations: {type: integer, minimum: 0, default: 100, description: "vae_kp<N>: iterations on the keypoint distance before the point-to-plane ones"}
          huber_mm: {type: number, exclusiveMinimum: 0, default: 2.0}
          scan_points: {type: integer, minimum: 0, default: 8192}
          correspondence_every: {type: integer, minimum: 1, default: 10}
      coded:
        type: object
        description: 3D-CODED (Groueix et al. 2018), PointNet encoder + template-deforming decoder, trained on the training scans
        additionalProperties: false
        default: {}
        properties:
          latent: {type: integer, minimum: 1, default: 256, description: code size}
          encoder_width: {type: integer, minimum: 1, default: 64}
          decoder_width: {type: integer, minimum: 4, default: 256}
          input_points: {type: integer, minimum: 1, default: 1024, description: scan points fed to the encoder}
          decoder_vertices: {type: integer, minimum: 1, default: 2048, description: template vertices supervised per training step}
          steps: {type: integer, minimum: 1, default: 600}
          batch_size: {type: integer, minimum: 1, default: 8}
          lr: {type: number, exclusiveMinimum: 0, default: 1.0e-3}
          checkpoint_every: {type: integer, minimum: 1, default: 100}
          log_every: {type: integer, minimum: 1, default: 10}
          opt_iterations: {type: integer, minimum: 0, default: 100, description: "3dcoded_opt: Adam iterations on the code for the Chamfer distance"}
          opt_lr: {type: number, exclusiveMinimum: 0, default: 5.0e-3}
          opt_points: {type: integer, minimum: 1, default: 4096, description: scan points of the Chamfer distance}
  prior_variants:
    type: object
    default: {}
    description: >-
      further priors per garment, each the prior block with these keys overridden (e.g.
      prior_x0: {prediction: sample}, the x0-prediction prior of the prediction study),
      trained into models/<garment>/<name>/ and sampled by registration variants that
      name it (`prior: prior_x0`)
    propertyNames: {pattern: "^prior_[A-Za-z0-9]+$"}
    additionalProperties: {type: object}
  experiments:
    type: object
    description: >-
      the paper's studies beside Table 2, one target each (workflow/rules/experiments.smk),
      writing metrics/<study>.{parquet,md} and figures/<study>.png: `noise` (each method on
      the clean and every noisy scan set of scans.noise), `table3` (the tau ablation),
      `seams` (registration with and without seam stitching, with the seams' opening),
      `prediction` (priors of different prediction targets) and `cross_subject` (every
      method trained on all subjects but one and tested on that one)
    additionalProperties: false
    default: {}
    properties:
      garments:
        type: array
        uniqueItems: true
        items: {type: string}
        default: []
        description: garments of every study (the paper's is tshirt1); empty = every garment
      noise:
        type: array
        uniqueItems: true
        items: {type: string}
        default: []
        description: >-
          methods of the noise study (coarse methods, registration variants, baselines),
          each run as <method>@<kind>_<level> on every noisy scan set of scans.noise
      table3:
        type: array
        uniqueItems: true
        items: {type: string}
        default: []
        description: registration variants that differ in tau (the paper's 40, 30, 20, 10, 0)
      seams:
        type: array
        uniqueItems: true
        items: {type: string}
        default: []
        description: registration variants with and without seam stitching (their `stitch`)
      prediction:
        type: array
        uniqueItems: true
        items: {type: string}
        default: []
        description: >-
          registration variants that differ in their prior (`prior`: the epsilon-prediction
          prior against a prior_variants entry such as x0-prediction)
      cross_subject:
        type: array
        uniqueItems: true
        items: {type: string}
        default: []
        description: >-
          methods of the cross-subject study (supplementary, "Cross-subject
          generalization"): on each garment of the studies, one fold per subject (fold k:
          the garment <garment>-fold<k>), every model trained on the other subjects'
          frames and tested on every splits.stride-th frame of subject k; needs at least
          two subjects
      in_all:
        type: boolean
        default: false
        description: >-
          build every study with the default target too (the smoke config, so that CI
          runs their wiring); otherwise `snakemake noise`, `table3`, `seams`,
          `prediction`, `cross_subject`
$defs:
  registration_variant:
    type: object
    additionalProperties: false
    properties:
      coarse:
        type: string
        enum: [synorim, mean, icp]
        description: coarse method whose targets guide the steps k > tau (default synorim)
      prior:
        type: string
        pattern: "^prior(_[A-Za-z0-9]+)?$"
        description: >-
          the prior it samples: models/<garment>/<prior>/, "prior" (the prior block) or a
          prior_variants entry (e.g. prior_x0 of the prediction study)
      keypoints:
        type: integer
        minimum: 0
        description: ">0: N_k ground-truth vertices replace the coarse targets (paper Table 4)"
      sample_steps:
        type: integer
        minimum: 1
        description: DDIM steps S (paper 50)
      tau:
        type: integer
        minimum: 0
        description: steps k > tau are guided by the coarse targets, k <= tau by point-to-plane (paper 20)
      rho:
        type: number
        exclusiveMinimum: 0
        description: guidance step size (normalised per frame as in DPS)
      rho_late:
        type: number
        minimum: 0
        description: >-
          step size of the point-to-plane stage (k <= tau) and the final repeats; 0 = rho
      max_step_rms:
        type: number
        exclusiveMinimum: 0
        description: cap of the RMS of one guidance update of x_t (noise units; default 0.2)
      final_repeats:
        type: integer
        minimum: 0
        description: repeats of the final denoising step with point-to-plane guidance
      final_rho_ratio:
        type: number
        exclusiveMinimum: 0
        maximum: 1
        description: >-
          the final repeats' step size decays geometrically from rho_late to rho_late
          times this (1 = constant)
      final_correspondence_every:
        type: integer
        minimum: 1
        description: >-
          the final repeats search the scan points' nearest vertices every n-th repeat
          (1 = every repeat)
      huber_coarse_mm:
        type: number
        exclusiveMinimum: 0
      huber_p2p_mm:
        type: number
        exclusiveMinimum: 0
      uncovered_weight:
        type: number
        minimum: 0
        description: >-
          weight of a pull on the vertices that are the nearest vertex of no scan point,
          towards the tangent plane of their own nearest scan point, in the late stage and
          the final repeats (0 = the paper's point-to-plane term alone)
      unpicked_anchor_weight:
        type: number
        minimum: 0
        description: >-
          weight of a pull of the same unpicked vertices towards the early stage's targets
          (SyNoRiM's), Huber width huber_coarse_mm, in the late stage and the final repeats
          (0 = none, the paper)
      batch_frames:
        type: integer
        minimum: 1
        description: frames per network pass
      max_points:
        type: integer
        minimum: 100
        description: scan points used by the point-to-plane guidance (a seeded subset per frame)
      samples:
        type: integer
        minimum: 1
        description: >-
          guided samples per frame, each from its own seeded x_T; the result is their
          vertex-wise mean, the posterior mean's estimate (1 = the paper's single sample;
          K costs K times the sampling)
      device:
        type: string
        pattern: "^(auto|cpu|mps|cuda(:[0-9]+)?)$"
        description: auto, cpu or cuda[:N]
      precision:
        enum: [fp32, bf16]
        description: >-
          bf16 runs the prior's network under bf16 autocast where the device computes bf16
          natively (AMX or AVX512-BF16 CPUs, Ampere or later GPUs; fp32 elsewhere). Its
          output and everything after it (UV maps, vertices, guidance) stay fp32.
      stitch:
        type: boolean
        description: >-
          seam stitching x <- Phi(Psi(x)) after every guided step (paper Sec. 3.2; default
          true); false registers without it, for the seams experiment
  clip:
    enum: [arm_swing, arm_raise, torso_twist, torso_bend, reach, walk, squat, kick,
           arms_crossed_overhead, high_kick, arms_diagonal_overhead, high_knee]
    description: a motion clip of clothreg.sim.motions
  garment:
    type: object
    additionalProperties: false
    required: [source]
    properties:
      source:
        enum: [simulate, ingest]
        description: simulate = the embedded default (MuJoCo); ingest = your own registered frames
      pattern:
        enum: [tshirt1, tshirt2, skirt1, skirt2]
        description: >-
          sewing pattern of a simulated garment (tshirt1, tshirt2, skirt1, skirt2); with
          `template`, the pattern whose cloth (material, garment kind) it is made of (default
          tshirt1)
      frames:
        type: string
        minLength: 1
        pattern: "\\S"
        description: ingest only; directory of per-frame OBJ/PLY meshes in the template's vertex order
      template:
        type: string
        minLength: 1
        description: >-
          template OBJ with per-corner UVs, in mm. ingest: the frames' template; simulate
          (optional): simulate this garment mesh as given (vertex order, UV wedges) instead
          of the sewn pattern, the mannequin fitted into it (a T-shirt: neck, waist and two
          sleeve openings). A relative path is relative to the working directory (the
          repository root)
      table:
        type: [string, "null"]
        default: null
        description: ingest only; optional CSV/parquet with columns source (file name), clip, subject
      units:
        enum: [mm, cm, m]
        default: mm
        description: ingest only; units of the input meshes (stored in millimetres)
      files:
        type: [string, "null"]
        default: null
        description: >-
          ingest only; glob of the frame files in `frames` (null = every .obj/.ply), e.g.
          'frame_*.ply' when the template or other meshes lie there
      subjects:
        type: array
        minItems: 1
        uniqueItems: true
        items: {enum: [subject_00, subject_01, subject_02, subject_03, subject_04]}
        description: >-
          simulate only; this garment's mannequins instead of simulation/subjects (e.g.
          four for the garment of the cross-subject study, one for the others)
      test_frames:
        type: [string, "null"]
        default: null
        description: >-
          another garment of this config, with source ingest and the same topology, whose
          frames (real captures) are this garment's test set: Procrustes-aligned to its mean
          shape, scanned and registered by every method (split `capture`); its simulated
          frames then feed training and validation only. That garment is only this test
          set: nothing is trained on it
      train_frames:
        type: [string, "null"]
        default: null
        description: >-
          another garment of this config, with source ingest and the same topology, whose
          frames (your registered real captures) join this garment's training set: they
          enter its Procrustes analysis with its own frames and are always training frames
          (never validation or test), so the prior, SyNoRiM, PCA, the VAE and 3D-CODED
          learn from simulated and real frames together. That garment is only this
          training data; it cannot also be test_frames
    allOf:
      - if: {properties: {source: {const: ingest}}}
        then: {required: [frames, template]}
      - if: {properties: {source: {const: simulate}}, not: {required: [template]}}
        then: {required: [pattern]}
