"""A user's garment template to simulate: checks, openings and the garment's own axes.

The template is simulated as given (its rest shape, vertex order and UV wedges). Its
openings (boundary loops) tell which way it is worn: a T-shirt has four (the waist, the
largest; the neck, between the two sleeves), and the neckline dips at the front.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from clothreg.errors import InputError
from clothreg.template import Template

# A garment is larger than this in millimetres; a smaller one was written in metres.
MIN_EXTENT_MM = 10.0


@dataclass(frozen=True)
class Opening:
    vertices: np.ndarray  # [n] vertex ids of the boundary loop
    centre: np.ndarray  # [3] mm
    radius: float  # mm, mean distance of the loop to its centre


@dataclass(frozen=True)
class Openings:
    neck: Opening
    waist: Opening
    sleeve_l: Opening  # on the wearer's +x side once placed
    sleeve_r: Opening
    rotation: np.ndarray  # [3, 3] rows: the garment's x (to sleeve_l), y (front), z (up)


def load_user_template(path: str | os.PathLike[str]) -> Template:
    """The template of ``path`` if it can be simulated, else one :class:`InputError`."""
    if not os.path.isfile(path):
        raise InputError(f"{path}: template file not found")
    template = Template.from_obj(path)  # refuses a template without UVs
    faces = template.faces
    if (faces[:, 0] == faces[:, 1]).any() or (faces[:, 1] == faces[:, 2]).any() \
            or (faces[:, 0] == faces[:, 2]).any():
        raise InputError(f"{path}: template has degenerate faces (a vertex repeated)")
    counts = edge_face_counts(faces)[1]
    if (counts > 2).any():
        raise InputError(f"{path}: template has non-manifold faces ({int((counts > 2).sum())} "
                         "edges shared by more than two faces)")
    unused = template.n_vertices - len(np.unique(faces))
    if unused:
        raise InputError(f"{path}: {unused} template vertices belong to no face")
    extent = float(np.ptp(template.vertices, axis=0).max())
    if extent < MIN_EXTENT_MM:
        raise InputError(f"{path}: template is {extent:.3g} across: looks like metres; "
                         "clothreg works in millimetres")
    return template


def edge_face_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges [E, 2] and the number of faces on each [E]."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]),
                    axis=1)
    return np.unique(edges, axis=0, return_counts=True)


def boundary_loops(vertices: np.ndarray, faces: np.ndarray) -> list[Opening]:
    """Every boundary loop (edges on one face only) with its centre and radius."""
    edges, counts = edge_face_counts(faces)
    border = edges[counts == 1]
    n = len(vertices)
    graph = sp.coo_matrix((np.ones(len(border)), (border[:, 0], border[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    loops = []
    for component in np.unique(label[border[:, 0]]):
        ids = np.flatnonzero(label == component)
        ring = border[label[border[:, 0]] == component]
        # Length-weighted centre: uneven vertex spacing along the loop does not pull it.
        mids = vertices[ring].mean(axis=1)
        lengths = np.linalg.norm(vertices[ring[:, 0]] - vertices[ring[:, 1]], axis=1)
        centre = (mids * lengths[:, None]).sum(0) / max(lengths.sum(), 1e-12)
        radius = float(np.linalg.norm(vertices[ids] - centre, axis=1).mean())
        loops.append(Opening(ids, centre, radius))
    return loops


def tshirt_openings(template: Template, path: str | os.PathLike[str]) -> Openings:
    """The neck, waist and sleeves of a T-shirt template and the axes they give."""
    loops = boundary_loops(template.vertices, template.faces)
    if len(loops) != 4:
        raise InputError(f"{path}: the mannequin cannot be fitted into this template: it has "
                         f"{len(loops)} openings, a T-shirt has 4 (neck, waist, two sleeves)")
    loops.sort(key=lambda o: o.radius)
    waist, rest = loops[-1], loops[:-1]

    def off_centre(k: int) -> float:  # the neck lies between the sleeves
        a, b = (rest[j].centre for j in range(3) if j != k)
        return float(np.linalg.norm(rest[k].centre - (a + b) / 2) / np.linalg.norm(a - b))

    k_neck = min(range(3), key=off_centre)
    neck = rest[k_neck]
    sleeve_a, sleeve_b = (rest[j] for j in range(3) if j != k_neck)
    up = _unit(neck.centre - waist.centre)
    across = _unit(_orthogonal(sleeve_a.centre - sleeve_b.centre, up))
    front = np.cross(up, across)
    # The neckline is lower at the front: height falls as the front coordinate grows.
    local = template.vertices[neck.vertices] - neck.centre
    if np.corrcoef(local @ front, local @ up)[0, 1] > 0:
        front = -front
    x = np.cross(front, up)  # the mannequin's +x ("_l" side) for z up, facing +y
    left, right = (sleeve_a, sleeve_b) if (sleeve_a.centre - sleeve_b.centre) @ x > 0 \
        else (sleeve_b, sleeve_a)
    return Openings(neck, waist, left, right, np.stack([x, front, up]))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _orthogonal(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    return v - (v @ axis) * axis
