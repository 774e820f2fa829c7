"""File formats: OBJ with UV wedges, per-frame meshes, point clouds."""
