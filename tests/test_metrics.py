"""The paper's metrics against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import trimesh

from clothreg.errors import InputError
from clothreg.evaluation import evaluate, failed_note, summarize, table2_markdown
from clothreg.metrics import (
    area_weighted_vertex_normals,
    frame_metrics,
    point_to_plane_errors,
    vertex_error,
)

# A unit square in the z = 0 plane, two triangles, normals +z.
SQUARE = np.array([[0.0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]])
FACES = np.array([[0, 1, 2], [0, 2, 3]])


def test_vertex_error_is_mean_distance():
    pred = SQUARE + np.array([[3.0, 4, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    assert vertex_error(pred, SQUARE) == pytest.approx(5.0 / 4)


def test_area_weighted_normals():
    # A vertex shared by a large face in z=0 and a small face in the x=0 plane: its
    # normal leans toward the large face's normal in proportion to the areas.
    verts = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 1], [0, 1, 0]])
    faces = np.array([[0, 1, 2], [0, 4, 3]])
    normals = area_weighted_vertex_normals(verts, faces)
    # Sum of 2·area·n: (0, 0, 100) from the large face, (1, 0, 0) from the small one.
    expected = np.array([1.0, 0, 100.0]) / np.hypot(1.0, 100.0)
    assert np.allclose(normals[0], expected)
    assert np.allclose(normals[1], [0, 0, 1]) and np.allclose(normals[3], [1, 0, 0])


def test_point_to_plane_sees_offsets_not_sliding():
    lifted = SQUARE + np.array([0, 0, 2.0])
    e_pt, e_ps = point_to_plane_errors(lifted, SQUARE, FACES)
    assert (e_pt, e_ps) == (pytest.approx(2.0), pytest.approx(2.0))
    # Sliding every vertex in-plane by less than half the spacing: nearest vertices stay
    # the same, the in-plane offsets are orthogonal to the normals.
    slid = SQUARE + np.array([1.0, 1.0, 0])
    e_pt, e_ps = point_to_plane_errors(slid, SQUARE, FACES)
    assert (e_pt, e_ps) == (pytest.approx(0.0), pytest.approx(0.0))
    assert frame_metrics(slid, SQUARE, FACES)["E_v"] == pytest.approx(np.sqrt(2))


def test_point_to_plane_is_asymmetric_by_nearest_vertex():
    # One predicted vertex pulled up by 8 mm: E_ps counts it with its own normal, E_pt
    # counts the ground-truth vertex whose nearest predicted vertex moved.
    pred = SQUARE.copy()
    pred[2, 2] = 8.0
    normals_pred = area_weighted_vertex_normals(pred, FACES)
    e_pt, e_ps = point_to_plane_errors(pred, SQUARE, FACES)
    assert e_pt == pytest.approx(8.0 / 4)
    assert e_ps == pytest.approx(abs(8.0 * normals_pred[2, 2]) / 4)


def test_summary_and_table():
    frames = pd.DataFrame({
        "method": ["a", "a", "b", "b"], "garment": ["g"] * 4,
        "split": ["interpolation", "interpolation", "interpolation", "extrapolation"],
        "frame": [0, 20, 0, 5], "E_v": [1.0, 3.0, 4.0, 6.0], "E_pt": [0.5] * 4,
        "E_ps": [0.25] * 4, "seconds": [1.0] * 4, "failed": False})
    summary = summarize(frames)
    a = summary[(summary.method == "a")].iloc[0]
    assert a.E_v == pytest.approx(2.0) and a.frames == 2 and a.failed == 0
    table = table2_markdown(summary)
    assert "**2.00**" in table and "0.50/0.25" in table and "| b | 4.00 |" in table
    assert "failed" not in table + failed_note(summary)


def test_a_fit_off_its_scan_is_flagged_in_the_table(tmp_path):
    """Of two results of the same frames, the one scaled x1.5 off its scans is flagged on
    every frame, named in frames.parquet's columns and counted in its Table-2 cell."""
    grid = trimesh.creation.box(extents=(300.0, 400.0, 20.0)).subdivide().subdivide()
    truth = np.stack([grid.vertices, grid.vertices + np.array([0.0, 0.0, 5.0])])
    scan_points = {f: trimesh.Trimesh(truth[f], grid.faces).sample(2000, seed=f)
                   for f in range(2)}
    splits = pd.DataFrame({"frame": [0, 1], "split": ["interpolation", "extrapolation"]})
    tables = []
    for method, scale in (("good", 1.0), ("off", 1.5)):
        np.savez(tmp_path / f"{method}.npz", frames=np.arange(2), vertices=truth * scale)
        tables.append(evaluate(method, "g", [tmp_path / f"{method}.npz"], truth, grid.faces,
                               splits, scan_points))
    frames = pd.concat(tables, ignore_index=True)
    assert list(frames["failed"]) == [False, False, True, True]
    assert (frames.loc[frames["failed"], "problem"].str.len() > 0).all()
    assert (frames.loc[~frames["failed"], "within_5mm"] > 0.99).all()
    summary = summarize(frames)
    table = table2_markdown(summary)
    assert table.count("(1 failed)") == 2 and "| good | **0.00** |" in table
    assert "clothreg register" in failed_note(summary)


def test_a_result_of_a_frame_without_a_scan_is_refused(tmp_path):
    grid = trimesh.creation.box(extents=(300.0, 400.0, 20.0))
    np.savez(tmp_path / "r.npz", frames=np.arange(2), vertices=np.stack([grid.vertices] * 2))
    splits = pd.DataFrame({"frame": [0, 1], "split": ["interpolation"] * 2})
    with pytest.raises(InputError, match=r"r\.npz: frame 1 has no scan"):
        evaluate("m", "g", [tmp_path / "r.npz"], np.stack([grid.vertices] * 2), grid.faces,
                 splits, {0: grid.vertices})


def test_a_degenerate_face_counts_its_whole_offset_in_the_fit_residual():
    """A face whose vertices snapped together (targets, a collapsed fit) has no normal:
    its points count by their distance, not as NaN, which would pass every threshold."""
    from clothreg.registration.residuals import FitThresholds, fit_problem, fit_residuals

    vertices = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [100, 0, 0], [100, 0, 0],
                         [100, 0, 0]])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    points = np.array([[100.0, 0, 10], [100, 10, 0], [2, 2, 0]])  # 10, 10 and 0 mm off
    residuals = fit_residuals(points, vertices, faces)
    assert residuals["p2p_rms_mm"] == pytest.approx(np.sqrt(200 / 3), rel=1e-5)
    assert residuals["within_5mm"] == pytest.approx(1 / 3)
    assert fit_problem({**residuals, "within_5mm": 1.0, "p2p_rms_mm": np.nan},
                       FitThresholds(extent_ratio=(0, np.inf))) is not None
