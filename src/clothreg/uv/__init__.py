"""UV displacement maps: the operators Φ (mesh -> map) and Ψ (map -> mesh).

The prior lives on R×R images of the displacement of a mesh from the mean shape
(paper, Sec. 3.1). A :class:`UVLayout` is built once per template and resolution:

* **Φ** (``to_map``) rasterises every UV triangle at the pixel centres: a covered pixel
  holds the barycentric blend of its triangle's three vertex displacements. Pixels
  within ``dilation`` pixels of a chart get the value at the nearest point of the
  nearest triangle, so that every wedge's bilinear footprint reads valid pixels. With
  ``refine="exact"`` the baked values are then corrected (the smallest change, solved
  once with a sparse LU and pre-computed into the matrix) so that bilinear reads at the
  wedges give back the vertex values: the round trip becomes exact, the wedges of a seam
  vertex read the same value and stitch is idempotent. Φ is one sparse matrix [R², V].
  At coarser R, ``refine="lsq"`` solves the same with a ridge (a least-squares
  compromise) and ``refine="smooth"`` with a smoothness regulariser, factorised once per
  chart (large meshes below 4 pixels a wedge, the paper's scale); ``refine="auto"``
  chooses (see :func:`auto_refine`).
* **Ψ** (``to_vertices``) samples the map bilinearly at every wedge's UV and averages the
  wedges of each vertex (the paper's rule for seam vertices): a sparse matrix [V, R²].
  A wedge ignores footprint pixels baked from another UV chart (no bleeding between
  islands closer than a pixel).
* **stitch** = Φ∘Ψ, applied in map space after each denoising step (Sec. 3.2).

Displacements are divided by a per-channel scale (fitted on the training frames,
stored with the layout) so that maps have roughly unit variance.

Map convention: ``maps[b, c, row, col]``, channel c = x, y, z of the displacement;
pixel (row, col) has its centre at UV ``u = (col + 0.5) / R``, ``v = 1 - (row + 0.5) / R``
(row 0 is the top of the image, so saved PNGs are upright). All operators are
batched, differentiable (custom autograd with the transposed matrix) and work on any
device and floating dtype; they are cached per (device, dtype).

Modules, one job each: ``raster`` (UV triangles at the pixel centres, bilinear
footprints; numpy only), ``operators`` (building Φ and the wedge sampling, the sparse
autograd product), ``smooth`` (the ``refine="smooth"`` correction), ``layout``
(:class:`~clothreg.uv.layout.UVLayout`, its persistence, batched baking), ``previews``
(PNGs) and ``stage`` (the ``bake_uv`` stage).
"""
