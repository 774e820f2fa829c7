"""Sewing patterns: 2D panels, triangulated, sewn into one 3D garment around the body.

Every panel is drawn in one "front view" plane (x to the body's side, z up, metres),
so that a seam's two edges have the very same 2D polyline. A panel belongs to the front
layer (y > 0) or the back layer (y < 0). Seams are either *silhouette* seams, where a
front panel meets a back panel (side seams, shoulders, sleeve seams), or *layer* seams
between panels of one layer (the armholes). Each layer is lifted off the plane by a
"pillow" inflation: ``y = ±k * sqrt(2 h)`` with ``-Δh = 1`` on the layer, ``h = 0`` on
its silhouette seams and free on open edges (hem, neckline, cuffs, waist). On a strip
of half-width ``w`` this gives an elliptic cross-section of depth ``k w``, so the
garment wraps the body like a real dressed garment before it settles. Seam vertices of
the panels are merged into one 3D vertex, while each panel keeps its own UV island:
a seam vertex has one position and several UV wedges, as in a real template.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from clothreg.errors import ConfigError
from clothreg.sim.mannequin import Subject

PATTERNS = ("tshirt1", "tshirt2", "skirt1", "skirt2")


@dataclass(frozen=True)
class Edge:
    """One polyline of a panel outline; ``seam`` names the seam it is sewn to (or None)."""

    points: np.ndarray  # [n, 2]
    seam: str | None


@dataclass(frozen=True)
class Panel:
    name: str
    layer: int  # +1 front, -1 back
    edges: tuple[Edge, ...]  # closed outline, counter-clockwise, consecutive end = start


@dataclass(frozen=True)
class Pattern:
    name: str
    kind: str  # "tshirt" or "skirt"
    panels: tuple[Panel, ...]
    silhouette_seams: frozenset[str]  # seams joining the front layer to the back layer
    depth_ratio: float  # k of the inflation
    attach_edges: frozenset[str] = frozenset()  # open edges pinned to the pelvis (waist)


@dataclass(eq=False)
class GarmentMesh:
    """The sewn 3D garment (metres) with UV wedges and bookkeeping for the simulator."""

    vertices: np.ndarray  # [V, 3]
    faces: np.ndarray  # [F, 3]
    uvs: np.ndarray  # [W, 2] in [0, 1]
    face_uvs: np.ndarray  # [F, 3]
    face_panel: np.ndarray  # [F] panel index
    panel_names: tuple[str, ...]
    attached: np.ndarray  # vertex ids pinned to the pelvis (skirt waist)
    kind: str
    extra: dict = field(default_factory=dict)


def _polyline(*points: tuple[float, float]) -> np.ndarray:
    return np.asarray(points, dtype=np.float64)


def _arc(center: tuple[float, float], radii: tuple[float, float], a0: float, a1: float,
         n: int = 12) -> np.ndarray:
    t = np.linspace(a0, a1, n)
    return np.stack([center[0] + radii[0] * np.cos(t), center[1] + radii[1] * np.sin(t)], 1)


def _mirror_x(points: np.ndarray) -> np.ndarray:
    return points[::-1] * np.array([-1.0, 1.0])


def tshirt_pattern(name: str, envelope: Subject, length: float = 0.66,
                   sleeve_length: float = 0.20, ease: float = 0.045) -> Pattern:
    """Front, back and four half-sleeve panels of a T-shirt, laid out for the T-pose."""
    j = envelope.rest_joints()
    z_sh = j["shoulder_l"][2]
    half_width = envelope.chest_radii()[0] + ease
    r_sleeve = envelope.upper_arm_radius() + 0.035
    x_cuff = j["shoulder_l"][0] + sleeve_length + 0.05
    z_ap, z_st = z_sh - r_sleeve, z_sh + r_sleeve
    neck_x, z_neck = envelope.neck_radius() + 0.04, z_sh + 0.10
    z_hem = z_sh - length

    def torso(layer: int) -> Panel:
        depth = 0.085 if layer > 0 else 0.025
        right_neck = _arc((0.0, z_neck), (neck_x, depth), -np.pi / 2, 0.0, 10)
        neckline = np.concatenate([_mirror_x(right_neck)[:-1], right_neck])[::-1]
        w = half_width
        edges = (
            Edge(_polyline((-w, z_hem), (w, z_hem)), None),  # hem
            Edge(_polyline((w, z_hem), (w, z_ap)), "side_r"),
            Edge(_polyline((w, z_ap), (w, z_st)), f"armhole_r{layer}"),
            Edge(_polyline((w, z_st), (neck_x, z_neck)), "shoulder_r"),
            Edge(neckline, None),
            Edge(_polyline((-neck_x, z_neck), (-w, z_st)), "shoulder_l"),
            Edge(_polyline((-w, z_st), (-w, z_ap)), f"armhole_l{layer}"),
            Edge(_polyline((-w, z_ap), (-w, z_hem)), "side_l"),
        )
        return Panel("front" if layer > 0 else "back", layer, edges)

    def sleeve(side: str, layer: int) -> Panel:
        s = 1.0 if side == "r" else -1.0
        w = half_width
        edges = [
            Edge(_polyline((s * w, z_ap), (s * x_cuff, z_ap)), f"underarm_{side}"),
            Edge(_polyline((s * x_cuff, z_ap), (s * x_cuff, z_st)), None),  # cuff
            Edge(_polyline((s * x_cuff, z_st), (s * w, z_st)), f"sleevetop_{side}"),
            Edge(_polyline((s * w, z_st), (s * w, z_ap)), f"armhole_{side}{layer}"),
        ]
        if s < 0:  # keep the outline counter-clockwise
            edges = [Edge(e.points[::-1], e.seam) for e in reversed(edges)]
        part = "front" if layer > 0 else "back"
        return Panel(f"sleeve_{side}_{part}", layer, tuple(edges))

    panels = (torso(1), torso(-1), sleeve("r", 1), sleeve("r", -1), sleeve("l", 1),
              sleeve("l", -1))
    silhouette = frozenset({"side_r", "side_l", "shoulder_r", "shoulder_l", "underarm_r",
                            "underarm_l", "sleevetop_r", "sleevetop_l"})
    return Pattern(name, "tshirt", panels, silhouette, depth_ratio=0.75)


def skirt_pattern(name: str, envelope: Subject, length: float, flare: float = 0.22,
                  ease: float = 0.02) -> Pattern:
    """Front and back panels of an A-line skirt; the waist is pinned to the pelvis."""
    z_waist = envelope.waist_height()
    w_waist = envelope.waist_radii()[0] + ease
    w_hip = envelope.hip_radii()[0] + ease + 0.015
    z_hip = z_waist - 0.11
    w_hem = w_hip + flare * (length - 0.11)
    z_hem = z_waist - length

    def panel(layer: int) -> Panel:
        right = _polyline((w_waist, z_waist), (w_hip, z_hip), (w_hem, z_hem))
        edges = (
            Edge(_polyline((-w_hem, z_hem), (w_hem, z_hem)), None),  # hem
            Edge(right[::-1], "side_r"),
            Edge(_polyline((w_waist, z_waist), (-w_waist, z_waist)), "waist"),
            Edge(_mirror_x(right[::-1]), "side_l"),
        )
        return Panel("front" if layer > 0 else "back", layer, edges)

    return Pattern(name, "skirt", (panel(1), panel(-1)), frozenset({"side_r", "side_l"}),
                   depth_ratio=0.72, attach_edges=frozenset({"waist"}))


def make_pattern(name: str, envelope: Subject) -> Pattern:
    if name in ("tshirt1", "tshirt2"):
        return tshirt_pattern(name, envelope)
    if name == "skirt1":
        return skirt_pattern(name, envelope, length=0.45)
    if name == "skirt2":
        return skirt_pattern(name, envelope, length=0.64, flare=0.20)
    raise ConfigError(f"unknown sewing pattern {name!r}; known patterns: {', '.join(PATTERNS)}")


# --------------------------------------------------------------------------- meshing


def _polygon_area(points: np.ndarray) -> float:
    x, y = points[:, 0], points[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _resample(points: np.ndarray, n: int) -> np.ndarray:
    """``n + 1`` points evenly spaced in arc length along a polyline (ends kept)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], 1)


def _edge_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def _triangulate_panel(panel: Panel, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate with ``triangle``; returns points, faces and a per-point sewn flag.

    Boundary samples are fixed (switch ``Y``: no Steiner points on the outline), so the
    two edges of a seam, sampled alike, meet point for point.
    """
    import triangle

    outline, sewn = [], []
    for edge in panel.edges:
        n = max(1, int(np.ceil(_edge_length(edge.points) / h)))
        pts = _resample(edge.points, n)[:-1]
        outline.append(pts)
        flags = np.full(len(pts), edge.seam is not None)
        sewn.append(flags)
    outline = np.concatenate(outline)
    sewn_flag = np.concatenate(sewn)
    # A corner belongs to the edge it starts and to the one before: sewn if either is.
    starts = np.cumsum([0] + [max(1, int(np.ceil(_edge_length(e.points) / h)))
                              for e in panel.edges])[:-1]
    for k, edge in enumerate(panel.edges):
        if edge.seam is not None:
            sewn_flag[(starts[(k + 1) % len(starts)]) % len(outline)] = True
    m = len(outline)
    segments = np.stack([np.arange(m), (np.arange(m) + 1) % m], 1)
    area = np.sqrt(3.0) / 4.0 * h * h
    tri = triangle.triangulate({"vertices": outline, "segments": segments},
                               f"pq28a{area:.10f}YQ")
    points = tri["vertices"]
    flags = np.zeros(len(points), dtype=bool)
    flags[:m] = sewn_flag
    if not np.allclose(points[:m], outline):
        raise RuntimeError(f"triangle moved the outline of panel {panel.name}")
    return points, tri["triangles"].astype(np.int64), flags


def _cotan_laplacian(points: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """Cotangent stiffness matrix and lumped area of a planar mesh (points [n, 2])."""
    n = len(points)
    rows, cols, vals = [], [], []
    area = np.zeros(n)
    p = np.concatenate([points, np.zeros((n, 1))], 1)
    for k in range(3):
        i, j, o = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3], faces[:, k]
        u, v = p[i] - p[o], p[j] - p[o]
        cot = np.einsum("ij,ij->i", u, v) / np.maximum(np.linalg.norm(np.cross(u, v), axis=1),
                                                       1e-12)
        rows += [i, j, i, j]
        cols += [j, i, i, j]
        vals += [-0.5 * cot, -0.5 * cot, 0.5 * cot, 0.5 * cot]
    tri_area = 0.5 * np.abs(np.cross(p[faces[:, 1]] - p[faces[:, 0]],
                                     p[faces[:, 2]] - p[faces[:, 0]])[:, 2])
    np.add.at(area, faces.ravel(), np.repeat(tri_area / 3.0, 3))
    stiffness = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                      np.concatenate(cols))), shape=(n, n))
    return stiffness, area


def _inflate(points: np.ndarray, faces: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """``sqrt(2 h)`` with ``-Δh = 1``, ``h = 0`` on ``fixed``: elliptic cross-sections."""
    stiffness, area = _cotan_laplacian(points, faces)
    free = ~fixed
    h = np.zeros(len(points))
    h[free] = spla.spsolve(stiffness[free][:, free].tocsc(), area[free])
    return np.sqrt(2.0 * np.maximum(h, 0.0))


def _key(point: np.ndarray) -> tuple[int, int]:
    return round(point[0] * 1e7), round(point[1] * 1e7)


def sew(pattern: Pattern, target_vertices: int) -> GarmentMesh:
    """Triangulate the panels at about ``target_vertices`` and sew them into one mesh."""
    flat_area = sum(abs(_polygon_area(np.concatenate([e.points[:-1] for e in p.edges])))
                    for p in pattern.panels)
    # Inflation adds surface; aim the flat spacing, then correct it once by the count.
    h = float(np.sqrt(1.25 * flat_area / (0.866 * max(target_vertices, 30))))
    first = _sew_at(pattern, h)
    h *= float(np.sqrt(len(first.vertices) / max(target_vertices, 30)))
    return _sew_at(pattern, h)


def _mesh_panels(pattern: Pattern, h: float) -> tuple[list[tuple], dict[int, list[int]]]:
    """Each panel (in the pattern's order) triangulated at spacing ``h``: its points,
    faces, sewn flags and silhouette-seam flags; and the panels' indices by layer."""
    layers: dict[int, list[int]] = {}
    panel_meshes = []
    for index, panel in enumerate(pattern.panels):
        points, faces, sewn = _triangulate_panel(panel, h)
        silhouette = np.zeros(len(points), dtype=bool)
        segments = [max(1, int(np.ceil(_edge_length(e.points) / h))) for e in panel.edges]
        offset = 0
        for edge, n in zip(panel.edges, segments, strict=True):
            if edge.seam in pattern.silhouette_seams:
                silhouette[(offset + np.arange(n + 1)) % sum(segments)] = True
            offset += n
        panel_meshes.append((points, faces, sewn, silhouette))
        layers.setdefault(panel.layer, []).append(index)
    return panel_meshes, layers


def _merge_layer(members: list[int], panel_meshes: list[tuple]
                 ) -> tuple[np.ndarray, list[bool], list[np.ndarray]]:
    """One layer's panels with their sewn points merged: the layer's points, whether each
    is fixed (on a silhouette seam), and each panel's point ids in the layer."""
    local: dict[tuple[int, int], int] = {}
    layer_points, layer_fixed, panel_maps = [], [], []
    for m in members:
        points, _, sewn, silhouette = panel_meshes[m]
        ids = np.empty(len(points), dtype=np.int64)
        for i, point in enumerate(points):
            key = _key(point)
            if sewn[i] and key in local:
                ids[i] = local[key]
                layer_fixed[ids[i]] |= silhouette[i]
                continue
            ids[i] = len(layer_points)
            if sewn[i]:
                local[key] = ids[i]
            layer_points.append(point)
            layer_fixed.append(bool(silhouette[i]))
        panel_maps.append(ids)
    return np.asarray(layer_points), layer_fixed, panel_maps


def _sew_at(pattern: Pattern, h: float) -> GarmentMesh:
    panel_meshes, layers = _mesh_panels(pattern, h)

    # Merge points inside each layer (layer seams), inflate the layer, then merge layers
    # along the silhouette seams, where both sides have y = 0.
    positions, uv_points, faces_all, face_uv_all, face_panel = [], [], [], [], []
    vertex_of: dict[tuple, int] = {}
    n_vertices = 0
    uv_offset = 0
    for layer, members in sorted(layers.items(), reverse=True):
        layer_points, layer_fixed, panel_maps = _merge_layer(members, panel_meshes)
        layer_faces = np.concatenate([panel_maps[k][panel_meshes[m][1]]
                                      for k, m in enumerate(members)])
        lift = _inflate(layer_points, layer_faces, np.asarray(layer_fixed))
        depth = pattern.depth_ratio * lift * layer
        # Global ids: silhouette points are shared between the two layers.
        global_id = np.empty(len(layer_points), dtype=np.int64)
        for i, point in enumerate(layer_points):
            key = ("s", *_key(point)) if layer_fixed[i] else (layer, i)
            if key not in vertex_of:
                vertex_of[key] = n_vertices
                positions.append([point[0], depth[i] if not layer_fixed[i] else 0.0, point[1]])
                n_vertices += 1
            global_id[i] = vertex_of[key]
        for k, m in enumerate(members):
            points, faces, *_ = panel_meshes[m]
            f = global_id[panel_maps[k][faces]]
            if layer > 0:  # outward normals: +y for the front layer
                f = f[:, ::-1]
                uv_faces = faces[:, ::-1] + uv_offset
            else:
                uv_faces = faces + uv_offset
            faces_all.append(f)
            face_uv_all.append(uv_faces)
            uv_points.append(points * np.array([-1.0 if layer > 0 else 1.0, 1.0]))
            face_panel.append(np.full(len(f), m))
            uv_offset += len(points)
    vertices = np.asarray(positions)
    attached = np.flatnonzero(_points_on_attach(vertices, pattern)) if pattern.attach_edges \
        else np.zeros(0, dtype=np.int64)
    faces = np.concatenate(faces_all)
    face_uvs = np.concatenate(face_uv_all)
    uvs = _pack_islands(uv_points)
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    if not used.all():
        raise RuntimeError("sewing left unreferenced vertices")
    return GarmentMesh(vertices, faces, uvs, face_uvs, np.concatenate(face_panel),
                       tuple(p.name for p in pattern.panels), attached, pattern.kind,
                       extra={"spacing_m": h})


def _points_on_attach(vertices: np.ndarray, pattern: Pattern) -> np.ndarray:
    """Vertices on an attached (waist) edge: the top line of the skirt panels."""
    z_top = max(float(e.points[:, 1].max()) for p in pattern.panels for e in p.edges
                if e.seam in pattern.attach_edges)
    return np.abs(vertices[:, 2] - z_top) < 1e-9


def _pack_islands(islands: list[np.ndarray], margin: float = 0.02) -> np.ndarray:
    """Place the UV islands side by side on shelves, scaled uniformly into [0, 1]."""
    boxes = [(p.min(0), p.max(0)) for p in islands]
    sizes = np.array([hi - lo for lo, hi in boxes])
    total_width = sizes[:, 0].sum() + margin * len(islands)
    shelf_width = max(np.sqrt(total_width * sizes[:, 1].max()), sizes[:, 0].max() + margin)
    placed, x, y, shelf_h = [], 0.0, 0.0, 0.0
    for (lo, _), size, pts in zip(boxes, sizes, islands, strict=True):
        if x + size[0] > shelf_width and x > 0:
            x, y, shelf_h = 0.0, y + shelf_h + margin, 0.0
        placed.append(pts - lo + np.array([x, y]))
        x += size[0] + margin
        shelf_h = max(shelf_h, size[1])
    allpts = np.concatenate(placed)
    scale = (1.0 - 2 * margin) / max(allpts.max(0).max(), 1e-9)
    return allpts * scale + margin
