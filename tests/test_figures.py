"""The report's pictures: the paper's error plot tells every method apart."""

from __future__ import annotations

import numpy as np
import pandas as pd
from PIL import Image

from clothreg.figures import error_plot, error_plot_points, method_colour, spread_frames


def test_method_colours_are_distinct_for_the_whole_table():
    colours = [method_colour(i) for i in range(20)]  # Table 2 has 12 rows
    assert len(set(colours)) == len(colours)


def test_error_plot_draws_each_method_in_its_own_colour(tmp_path):
    methods = [f"method_{i}" for i in range(12)]
    rows = [{"method": m, "garment": g, "split": split, "frame": f, "E_v": 10.0 + i,
             "E_pt": 1.0 + i / 4, "E_ps": 1.5 + i / 4, "failed": False}
            for i, m in enumerate(methods) for g in ("tshirt1", "skirt1")
            for split in ("interpolation", "extrapolation") for f in range(2)]
    path = tmp_path / "error_plot.png"
    error_plot(pd.DataFrame(rows), path)
    pixels = np.asarray(Image.open(path).convert("RGB")).reshape(-1, 3).astype(int)
    drawn = {tuple(p) for p in pixels}
    for i in range(len(methods)):
        rgb = tuple(round(255 * c) for c in method_colour(i)[:3])
        # Marker interiors are drawn in the method's exact colour (anti-aliasing aside).
        assert any(max(abs(a - b) for a, b in zip(rgb, p, strict=True)) <= 1 for p in drawn), i
    assert not list(tmp_path.glob("*.tmp*"))  # written atomically


def test_error_plot_labels_count_the_failed_fits():
    rows = pd.DataFrame({"method": ["a", "a", "b", "b"], "garment": "g",
                         "split": ["interpolation"] * 4, "frame": [0, 1, 0, 1],
                         "E_v": 1.0, "E_pt": 1.0, "E_ps": 1.0,
                         "failed": [False, False, True, True]})
    assert list(error_plot_points(rows)["label"]) == ["a (int.)", "b (int., 2 failed)"]


def test_figure_frames_are_spread_over_the_split():
    rare_clip = range(240, 280)
    assert spread_frames(rare_clip, 2) == [250, 270]  # mid-motion, not the rest-pose start
    assert spread_frames([5, 3, 3, 1], 1) == [3]
    assert spread_frames([1, 2], 5) == [1, 2]
    assert spread_frames([], 2) == []
