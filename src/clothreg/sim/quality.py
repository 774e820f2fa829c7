"""Quality report of a simulated garment: strain, body penetration, jumps and wrinkles.

Per frame: edge strain against the unstressed sewn garment, the share of vertices more
than 2 mm inside the mannequin, the largest vertex jump from the previous frame of the
same clip, and the wrinkle measure: the mean dihedral angle between adjacent faces
(degrees; a smooth surface has a small one, folds raise it), compared with the sewn
garment's (``rest``) and with the settled template's.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from clothreg.atomic import atomic_path, save_json, save_parquet
from clothreg.errors import InputError
from clothreg.sim.mannequin import signed_distance

INSIDE_MM = 2.0


def unique_edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def interior_edge_faces(faces: np.ndarray) -> np.ndarray:
    """[E, 2] the two faces of every interior edge."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(faces)), 3)
    order = np.lexsort((e[:, 1], e[:, 0]))
    e, owner = e[order], owner[order]
    same = np.all(e[1:] == e[:-1], axis=1)
    return np.stack([owner[:-1][same], owner[1:][same]], axis=1)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    n = np.cross(vertices[..., faces[:, 1], :] - vertices[..., faces[:, 0], :],
                 vertices[..., faces[:, 2], :] - vertices[..., faces[:, 0], :])
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def mean_dihedral_deg(vertices: np.ndarray, faces: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Mean angle between the normals of adjacent faces, per frame ([..., V, 3] in)."""
    n = face_normals(vertices, faces)
    cos = np.clip(np.einsum("...i,...i->...", n[..., pairs[:, 0], :], n[..., pairs[:, 1], :]),
                  -1.0, 1.0)
    return np.degrees(np.arccos(cos)).mean(axis=-1)


def edge_strain(vertices: np.ndarray, rest: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """|length / rest length - 1| of every edge, per frame."""
    rest_len = np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=-1)
    length = np.linalg.norm(vertices[..., edges[:, 0], :] - vertices[..., edges[:, 1], :],
                            axis=-1)
    return np.abs(length / rest_len - 1.0)


def frame_quality(vertices: np.ndarray, frames: pd.DataFrame, faces: np.ndarray,
                  rest: np.ndarray, template: np.ndarray, poses: np.ndarray,
                  sizes: np.ndarray, types: np.ndarray, subjects: list[str]) -> pd.DataFrame:
    """One row per frame (all lengths in mm)."""
    edges, pairs = unique_edges(faces), interior_edge_faces(faces)
    rows = []
    previous_key = None
    for i in range(len(vertices)):
        v = np.asarray(vertices[i], dtype=np.float64)
        strain = edge_strain(v, rest, edges)
        s = subjects.index(frames["subject"].iloc[i])
        sdf = signed_distance(v, types, sizes[s], poses[i, :, :3], poses[i, :, 3:])
        key = (frames["subject"].iloc[i], frames["clip"].iloc[i])
        jump = (float(np.linalg.norm(v - vertices[i - 1], axis=1).max())
                if key == previous_key else 0.0)
        previous_key = key
        rows.append({"frame": int(frames["frame"].iloc[i]), "clip": key[1], "subject": key[0],
                     "finite": bool(np.isfinite(v).all()),
                     "max_strain": float(strain.max()), "median_strain": float(np.median(strain)),
                     "inside_share": float((sdf < -INSIDE_MM).mean()),
                     "max_jump_mm": jump, "mean_dihedral_deg": float(
                         mean_dihedral_deg(v, faces, pairs))})
    table = pd.DataFrame(rows)
    table["wrinkle_vs_rest"] = table["mean_dihedral_deg"] / float(
        mean_dihedral_deg(rest, faces, pairs))
    table["wrinkle_vs_template"] = table["mean_dihedral_deg"] / float(
        mean_dihedral_deg(template, faces, pairs))
    return table


def summarize(per_frame: pd.DataFrame, extrapolation: np.ndarray) -> pd.DataFrame:
    """One row per (subject, clip) plus a row ``clip == "all"``."""
    per_frame = per_frame.assign(extrapolation=extrapolation)

    def agg(group: pd.DataFrame) -> dict:
        return {"frames": len(group), "finite": bool(group["finite"].all()),
                "max_strain": group["max_strain"].max(),
                "median_strain": group["median_strain"].median(),
                "inside_share": group["inside_share"].mean(),
                "max_jump_mm": group["max_jump_mm"].max(),
                "mean_dihedral_deg": group["mean_dihedral_deg"].mean(),
                "wrinkle_vs_rest": group["wrinkle_vs_rest"].mean(),
                "wrinkle_vs_template": group["wrinkle_vs_template"].mean(),
                "extrapolation": bool(group["extrapolation"].any())}

    rows = [{"subject": s, "clip": c, **agg(g)}
            for (s, c), g in per_frame.groupby(["subject", "clip"], sort=False)]
    rows.append({"subject": "all", "clip": "all", **agg(per_frame)})
    return pd.DataFrame(rows)


def garment_quality(folder: str | os.PathLike[str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(summary, per-frame) tables of a simulated garment folder."""
    from clothreg.dataset import load_garment
    from clothreg.io.read import load_npy

    folder = Path(folder)
    data = load_garment(folder)
    needed = ("rest_vertices", "mannequin_poses", "mannequin_sizes", "mannequin_types")
    missing = [n for n in needed if not (folder / f"{n}.npy").is_file()]
    if missing:
        raise InputError(f"{folder}: not a simulated garment (missing {', '.join(missing)})")
    arrays = {n: load_npy(folder / f"{n}.npy", n) for n in needed}
    per_frame = frame_quality(
        data.vertices, data.frames, data.template.faces, arrays["rest_vertices"].astype(float),
        data.template.vertices, arrays["mannequin_poses"].astype(float),
        arrays["mannequin_sizes"].astype(float), arrays["mannequin_types"],
        list(data.meta["subjects"]))
    extrapolation = data.frames.get("extrapolation", pd.Series(False, index=data.frames.index))
    return summarize(per_frame, np.asarray(extrapolation, dtype=bool)), per_frame


def render_frames(folder: str | os.PathLike[str], per_frame: pd.DataFrame,
                  out: str | os.PathLike[str]) -> list[Path]:
    """PNG renders: the template, the most wrinkled ordinary frame and a rare-clip frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from clothreg.dataset import load_garment

    data = load_garment(folder)
    faces = data.template.faces
    extrap = np.asarray(data.frames.get("extrapolation", False), dtype=bool) \
        & np.ones(len(data.frames), dtype=bool)
    ordinary = per_frame[~extrap]
    picks = [("template", data.template.vertices)]
    if len(ordinary):
        i = int(ordinary["mean_dihedral_deg"].idxmax())
        picks.append((f"frame {i} ({per_frame['clip'][i]}, most wrinkled)", data.vertices[i]))
    if extrap.any():
        rare = np.flatnonzero(extrap)
        i = int(rare[len(rare) // 2])
        picks.append((f"frame {i} ({per_frame['clip'][i]}, extrapolation)", data.vertices[i]))
    out = Path(out)
    paths = []
    light = np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5])
    for name, views in (("front", (10, 90)), ("side", (10, 20))):
        fig = plt.figure(figsize=(3.6 * len(picks), 4.0), dpi=100)
        for k, (title, verts) in enumerate(picks):
            v = np.asarray(verts, dtype=np.float64)
            shade = 0.25 + 0.75 * np.abs(face_normals(v, faces) @ light)
            ax = fig.add_subplot(1, len(picks), k + 1, projection="3d")
            ax.add_collection3d(Poly3DCollection(v[faces], facecolors=np.c_[
                shade * 0.55, shade * 0.7, shade * 0.95], edgecolor="none"))
            lo, hi = v.min(0), v.max(0)
            c, r = (lo + hi) / 2, (hi - lo).max() / 2
            ax.set(xlim=(c[0] - r, c[0] + r), ylim=(c[1] - r, c[1] + r),
                   zlim=(c[2] - r, c[2] + r), title=title)
            ax.view_init(elev=views[0], azim=views[1])
            ax.set_box_aspect(None, zoom=1.35)
            ax.set_axis_off()
        fig.subplots_adjust(left=0, right=1, bottom=0, top=0.93, wspace=0)
        path = out / f"render_{name}.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png")
        plt.close(fig)
        paths.append(path)
    return paths


def write_quality(folder: str | os.PathLike[str], out: str | os.PathLike[str]) -> pd.DataFrame:
    summary, per_frame = garment_quality(folder)
    out = Path(out)
    save_parquet(out / "frames.parquet", per_frame)
    overall = summary.iloc[-1].to_dict()
    save_json(out / "summary.json", {k: (v.item() if hasattr(v, "item") else v)
                                     for k, v in overall.items()})
    render_frames(folder, per_frame, out)
    save_parquet(out / "quality.parquet", summary)  # last: the table the workflow asks for
    return summary
