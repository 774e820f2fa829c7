"""UVLayout: Φ, Ψ, stitching and the normalisation of one template at one resolution,
its persistence (``.safetensors``/``.npz``) and batched baking of vertex sequences."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch

from clothreg.atomic import atomic_path
from clothreg.errors import InputError
from clothreg.io.read import load_npz, reading
from clothreg.template import Template
from clothreg.uv.operators import SparseOperator, build_operators, sparse_apply, wedge_average

LAYOUT_VERSION = 1


@dataclass(eq=False)
class UVLayout:
    """Φ, Ψ and the mask of one template at one resolution (see :mod:`clothreg.uv`).

    Build with :meth:`from_template`; fit the normalisation with :meth:`fit_scale`;
    persist with :meth:`save` / :meth:`load` (safetensors, no pickle).
    """

    resolution: int
    phi: sp.csr_matrix  # [R², V] float64: vertex displacements (mm) -> pixel values (mm)
    sample: sp.csr_matrix  # [W, R²] float64: bilinear read of every wedge
    wedge_vertex: np.ndarray  # [W] int64, the vertex of each wedge
    mask_flat: np.ndarray  # [R²] bool, pixels that carry a value (covered or dilated)
    coverage_flat: np.ndarray  # [R²] bool, pixels whose centre a UV triangle covers
    mean_shape: np.ndarray  # [V, 3] float64, mm
    faces: np.ndarray  # [F, 3] int64 (kept so stages can rebuild meshes)
    scale_mm: np.ndarray = field(default_factory=lambda: np.ones(3))  # [3] per channel
    settings: dict = field(default_factory=dict)
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    _cache: dict = field(default_factory=dict, repr=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_template(cls, template: Template | str | os.PathLike[str], resolution: int,
                      dilation: float = 2.0, refine_iterations: int = 0,
                      prune: float = 1e-7, refine: str = "none",
                      ridge: float = 1e-8, fit_box: bool = False,
                      box_margin: float = 0.02) -> UVLayout:
        """Build the layout of a template (its positions are the mean shape).

        ``template``: a :class:`Template` or the path of a template OBJ with per-corner
        UVs. ``dilation``: how many pixels beyond the charts are filled (>= 1.5 so every
        bilinear footprint is valid). ``refine``: ``"none"`` (the plain barycentric
        bake), ``"exact"`` (the smallest correction of the bake after which every wedge
        reads exactly its vertex's value: exact round trip and seams), ``"lsq"`` (the
        same with a ridge: a least-squares compromise where pixels are too coarse for
        exactness), ``"smooth"`` (least squares with a smoothness regulariser on the
        correction: near exact below 4 pixels a wedge, for large meshes; see
        :mod:`clothreg.uv.smooth`) or ``"auto"`` (exact when there are >= 4 baked pixels
        per wedge, else lsq for small meshes and smooth for large ones, or none at very
        coarse R; see :func:`auto_refine`).
        ``refine_iterations``: further Landweber steps towards the same goal (cheap,
        approximate; 0 = none). ``prune``: matrix entries below it are dropped.
        ``fit_box``: stretch the UVs' bounding box (per axis) to ``[box_margin,
        1 - box_margin]`` before baking, so a layout that leaves much of the unit square
        empty gets more pixels per wedge; the map then no longer lines up with the
        template's texture UVs (use :meth:`layout_uvs`, :attr:`sample`).
        """
        if not isinstance(template, Template):
            template = Template.from_obj(template)
        if resolution < 4:
            raise InputError(f"uv resolution must be >= 4, got {resolution}")
        if (template.uvs < 0).any() or (template.uvs > 1).any():
            raise InputError("template UVs must lie in [0, 1]")
        uv_scale, uv_offset = np.ones(2), np.zeros(2)
        if fit_box:
            lo, hi = template.uvs.min(axis=0), template.uvs.max(axis=0)
            uv_scale = (1.0 - 2.0 * box_margin) / np.maximum(hi - lo, 1e-9)
            uv_offset = box_margin - lo * uv_scale
            template = Template(template.vertices, template.faces,
                                template.uvs * uv_scale + uv_offset, template.face_wedges,
                                template.wedge_vertex)
        phi, sample, mask, coverage, applied = build_operators(
            template, resolution, dilation, refine_iterations, prune, refine, ridge)
        settings = {"dilation": float(dilation), "refine_iterations": int(refine_iterations),
                    "prune": float(prune), "refine": refine, "ridge": float(ridge),
                    "refine_applied": applied, "uv_scale": uv_scale.tolist(),
                    "uv_offset": uv_offset.tolist()}
        return cls(resolution=resolution, phi=phi, sample=sample,
                   wedge_vertex=np.asarray(template.wedge_vertex, np.int64), mask_flat=mask,
                   coverage_flat=coverage, mean_shape=np.asarray(template.vertices, float),
                   faces=np.asarray(template.faces, np.int64), settings=settings)

    # ------------------------------------------------------------------ properties
    @property
    def n_vertices(self) -> int:
        return self.phi.shape[1]

    @property
    def n_wedges(self) -> int:
        return self.sample.shape[0]

    def layout_uvs(self, uvs: np.ndarray) -> np.ndarray:
        """Template UVs [.., 2] -> the UVs this layout's maps use (identity unless the
        layout was built with ``fit_box``)."""
        scale = np.asarray(self.settings.get("uv_scale", [1.0, 1.0]))
        offset = np.asarray(self.settings.get("uv_offset", [0.0, 0.0]))
        return np.asarray(uvs, dtype=np.float64) * scale + offset

    @cached_property
    def psi(self) -> sp.csr_matrix:
        """[V, R²] float64: the wedge reads averaged per vertex (Ψ without scale/mean)."""
        return (wedge_average(self.wedge_vertex, self.n_vertices) @ self.sample).tocsr()

    @property
    def mask(self) -> torch.Tensor:
        """[R, R] bool on the layout's device: pixels that carry a value (charts + ring)."""
        return self._tensor("mask", self.mask_flat.reshape(self.resolution, self.resolution))

    @property
    def coverage(self) -> torch.Tensor:
        """[R, R] bool: pixels whose centre lies inside a UV triangle (no dilation)."""
        return self._tensor("coverage",
                            self.coverage_flat.reshape(self.resolution, self.resolution))

    @property
    def scale(self) -> torch.Tensor:
        """[3] float32 per-channel scale (mm): map value = displacement / scale."""
        return self._tensor("scale", self.scale_mm.astype(np.float32))

    @property
    def mean(self) -> torch.Tensor:
        """[V, 3] float32 mean shape (mm) on the layout's device."""
        return self._tensor("mean", self.mean_shape.astype(np.float32))

    def _tensor(self, name: str, array: np.ndarray) -> torch.Tensor:
        key = (name, self.device)
        if key not in self._cache:
            self._cache[key] = torch.from_numpy(np.ascontiguousarray(array)).to(self.device)
        return self._cache[key]

    def _operator(self, name: str) -> SparseOperator:
        key = ("operator", name)
        if key not in self._cache:
            matrix = {"phi": self.phi, "psi": self.psi, "sample": self.sample}[name]
            self._cache[key] = SparseOperator(matrix)
        return self._cache[key]

    def to(self, device: str | torch.device) -> UVLayout:
        """The same layout with its tensors on ``device`` (operators built lazily there)."""
        return UVLayout(self.resolution, self.phi, self.sample, self.wedge_vertex,
                        self.mask_flat,
                        self.coverage_flat, self.mean_shape, self.faces, self.scale_mm.copy(),
                        dict(self.settings), torch.device(device))

    # ------------------------------------------------------------------ raw operators
    def apply_phi(self, displacement: torch.Tensor) -> torch.Tensor:
        """Raw Φ: displacements [B, V, C] -> maps [B, C, R, R] (same units, no scaling)."""
        batch, n_vert, channels = displacement.shape
        self._check_vertices(n_vert)
        x = displacement.permute(0, 2, 1).reshape(batch * channels, n_vert)
        out = sparse_apply(self._operator("phi"), x)  # [B*C, R²]
        r = self.resolution
        return out.reshape(batch, channels, r, r)

    def apply_psi(self, maps: torch.Tensor) -> torch.Tensor:
        """Raw Ψ: maps [B, C, R, R] -> per-vertex values [B, V, C] (no scaling, no mean)."""
        batch, channels, r, r2 = maps.shape
        if r != self.resolution or r2 != self.resolution:
            raise ValueError(f"maps are {r}x{r2}, layout is {self.resolution}")
        x = maps.reshape(batch * channels, r * r)
        out = sparse_apply(self._operator("psi"), x)  # [B*C, V]
        return out.reshape(batch, channels, self.n_vertices).permute(0, 2, 1)

    def read_wedges(self, maps: torch.Tensor) -> torch.Tensor:
        """Bilinear reads at every wedge: maps [B, C, R, R] -> [B, W, C] (raw, no scaling).

        Ψ is the per-vertex average of these; after :meth:`stitch` the wedges of a seam
        vertex read (nearly) the same value.
        """
        batch, channels, r, _ = maps.shape
        x = maps.reshape(batch * channels, r * r)
        out = sparse_apply(self._operator("sample"), x)  # [B*C, W]
        return out.reshape(batch, channels, self.n_wedges).permute(0, 2, 1)

    def _check_vertices(self, n_vert: int) -> None:
        if n_vert != self.n_vertices:
            raise ValueError(f"expected {self.n_vertices} vertices, got {n_vert}")

    # ------------------------------------------------------------------ public API
    def to_map(self, vertices: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Φ of the displacement from the mean shape, normalised by :attr:`scale`.

        ``vertices``: [B, V, 3] or [V, 3] positions in mm (normalised frame), tensor or
        array (arrays become float32 on the layout's device). Returns maps [B, 3, R, R]
        (a batch of one for [V, 3] input) in units of the per-channel scale; pixels
        outside :attr:`mask` are 0.
        """
        vertices = self._as_tensor(vertices)
        if vertices.ndim == 2:
            vertices = vertices[None]
        mean = self.mean.to(vertices.dtype)
        scale = self.scale.to(vertices.dtype)
        return self.apply_phi((vertices - mean) / scale)

    def to_vertices(self, maps: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Ψ: maps [B, 3, R, R] (normalised) -> vertex positions [B, V, 3] in mm.

        Reads each wedge bilinearly, averages the wedges of a vertex, multiplies by the
        scale and adds the mean shape.
        """
        maps = self._as_tensor(maps)
        if maps.ndim == 3:
            maps = maps[None]
        scale = self.scale.to(maps.dtype)
        return self.apply_psi(maps) * scale + self.mean.to(maps.dtype)

    def stitch(self, maps: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Seam stitching Φ∘Ψ in map space: [B, 3, R, R] -> [B, 3, R, R] (normalised).

        Averages the seam wedges of each vertex and re-bakes, so that both sides of a
        seam carry the same values (the sampler applies it after every step).
        """
        maps = self._as_tensor(maps)
        if maps.ndim == 3:
            maps = maps[None]
        return self.apply_phi(self.apply_psi(maps))

    def _as_tensor(self, value: torch.Tensor | np.ndarray) -> torch.Tensor:
        if isinstance(value, torch.Tensor):
            return value
        return torch.as_tensor(np.asarray(value, dtype=np.float32), device=self.device)

    # ------------------------------------------------------------------ normalisation
    def fit_scale(self, vertices: np.ndarray, floor_mm: float = 1e-3) -> np.ndarray:
        """Set the per-channel scale to the RMS displacement of ``vertices`` [F, V, 3].

        RMS about zero (not the std) so that map value 0 stays the mean shape. Returns
        the scale (mm, [3]).
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        if vertices.ndim != 3 or vertices.shape[1:] != self.mean_shape.shape:
            raise InputError(f"fit_scale: vertices have shape {vertices.shape}, expected "
                             f"[frames, {self.n_vertices}, 3]")
        if len(vertices) == 0:
            raise InputError("fit_scale: no training frames")
        sq = np.zeros(3)
        for frame in vertices:  # frame by frame: vertices may be a memory map
            sq += ((frame - self.mean_shape) ** 2).sum(axis=0)
        rms = np.sqrt(sq / (len(vertices) * self.n_vertices))
        # A channel that barely moves (a flat test garment) would blow up its map values.
        self.scale_mm = np.maximum(rms, max(floor_mm, 0.01 * float(rms.max())))
        self._cache = {k: v for k, v in self._cache.items() if k[0] != "scale"}
        return self.scale_mm

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the layout (operators, mask, mean shape, scale) to ``.safetensors``/``.npz``."""
        path = Path(path)
        arrays = {
            "phi_indptr": self.phi.indptr.astype(np.int64),
            "phi_indices": self.phi.indices.astype(np.int64),
            "phi_data": self.phi.data.astype(np.float64),
            "sample_indptr": self.sample.indptr.astype(np.int64),
            "sample_indices": self.sample.indices.astype(np.int64),
            "sample_data": self.sample.data.astype(np.float64),
            "wedge_vertex": self.wedge_vertex.astype(np.int64),
            "mask": self.mask_flat.astype(np.uint8),
            "coverage": self.coverage_flat.astype(np.uint8),
            "mean_shape": self.mean_shape.astype(np.float64),
            "faces": self.faces.astype(np.int64),
            "scale_mm": self.scale_mm.astype(np.float64),
        }
        meta = {"version": LAYOUT_VERSION, "resolution": self.resolution,
                "n_vertices": self.n_vertices, "settings": self.settings}
        with atomic_path(path) as tmp:
            if path.suffix == ".safetensors":
                from safetensors.numpy import save_file

                # safetensors silently mis-stores non-C-contiguous arrays: make sure.
                arrays = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
                save_file(arrays, str(tmp), metadata={"clothreg_uv": json.dumps(meta)})
            elif path.suffix == ".npz":
                with open(tmp, "wb") as fh:
                    np.savez_compressed(fh, meta=np.array(json.dumps(meta)), **arrays)
            else:
                raise InputError(f"{path}: layout must be .safetensors or .npz")

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> UVLayout:
        """Read a layout written by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such UV layout file")
        if path.suffix not in (".safetensors", ".npz"):
            raise InputError(f"{path}: not a UV layout (a .safetensors or .npz file, e.g. "
                             "bake-uv's layout.safetensors)")
        with reading(path, "UV layout"):
            if path.suffix == ".safetensors":
                from safetensors import safe_open
                from safetensors.numpy import load_file

                arrays = load_file(str(path))
                with safe_open(str(path), framework="numpy") as fh:
                    meta = json.loads(fh.metadata()["clothreg_uv"])
            else:
                arrays = load_npz(path, "UV layout")
                meta = json.loads(str(arrays.pop("meta")))
        r, n_vert = int(meta["resolution"]), int(meta["n_vertices"])
        phi = sp.csr_matrix((arrays["phi_data"], arrays["phi_indices"], arrays["phi_indptr"]),
                            shape=(r * r, n_vert))
        wedge_vertex = arrays["wedge_vertex"].astype(np.int64)
        sample = sp.csr_matrix((arrays["sample_data"], arrays["sample_indices"],
                                arrays["sample_indptr"]), shape=(len(wedge_vertex), r * r))
        return cls(resolution=r, phi=phi, sample=sample, wedge_vertex=wedge_vertex,
                   mask_flat=arrays["mask"].astype(bool),
                   coverage_flat=arrays["coverage"].astype(bool),
                   mean_shape=arrays["mean_shape"], faces=arrays["faces"],
                   scale_mm=arrays["scale_mm"], settings=dict(meta.get("settings", {})))


def bake_maps(layout: UVLayout, vertices: np.ndarray, out: np.ndarray | None = None,
              batch: int = 32) -> np.ndarray:
    """Normalised maps float32 [N, 3, R, R] of ``vertices`` [N, V, 3] (mm), in batches.

    ``out`` may be a (memory-mapped) array to fill in place.
    """
    r = layout.resolution
    if out is None:
        out = np.empty((len(vertices), 3, r, r), dtype=np.float32)
    with torch.no_grad():
        for start in range(0, len(vertices), batch):
            chunk = torch.from_numpy(np.asarray(vertices[start:start + batch], np.float32))
            out[start:start + batch] = layout.to_map(chunk).numpy()
    return out


def round_trip_errors(layout: UVLayout, vertices: np.ndarray, batch: int = 32) -> np.ndarray:
    """Per-vertex |Ψ(Φ(V)) - V| (mm) [N, V] of ``vertices`` [N, V, 3]."""
    errors = []
    with torch.no_grad():
        for start in range(0, len(vertices), batch):
            chunk = torch.from_numpy(np.asarray(vertices[start:start + batch], np.float64))
            back = layout.to_vertices(layout.to_map(chunk))
            errors.append(torch.linalg.norm(back - chunk, dim=-1).numpy())
    return np.concatenate(errors) if errors else np.zeros((0, layout.n_vertices))
