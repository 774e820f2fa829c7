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
  garments:
    type: object
    minProperties: 1
    description: garments of this run, by name
    propertyNames:
      pattern: "^[A-Za-z0-9_]+$"
    additionalProperties:
      $ref: "#/$defs/garment"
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
$defs:
  garment:
    type: object
    additionalProperties: false
    required: [source]
    properties:
      source:
        enum: [simulate, ingest]
        description: simulate = the embedded default (MuJoCo); ingest = your own registered frames
      pattern:
        type: string
        description: sewing pattern of a simulated garment (tshirt1, tshirt2, skirt1, skirt2)
      frames:
        type: string
        description: ingest only; directory of per-frame OBJ/PLY meshes in the template's vertex order
      template:
        type: string
        description: ingest only; template OBJ with per-corner UVs
      table:
        type: [string, "null"]
        default: null
        description: ingest only; optional CSV/parquet with columns source (file name), clip, subject
      units:
        enum: [mm, cm, m]
        default: mm
        description: ingest only; units of the input meshes (stored in millimetres)
    allOf:
      - if: {properties: {source: {const: ingest}}}
        then: {required: [frames, template]}
