"""The smoothness-regularised least-squares bake (``uv.refine: smooth``) and when ``auto``
picks it: below 4 baked pixels a wedge on large meshes (the paper's scale)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import grid_template
from test_uv import _real_aligned, _round_trip

from clothreg.prior.quality import seam_gaps
from clothreg.uv.layout import UVLayout
from clothreg.uv.operators import auto_refine


def _wrinkled(template) -> np.ndarray:
    """Positions plus wrinkles of about 2 mesh spacings (the plain bake blurs them)."""
    v = template.vertices
    return v + np.stack([np.zeros(len(v)), 8 * np.sin(v[:, 0] / 15),
                         8 * np.sin(v[:, 1] / 17)], axis=1)


def _bake(template, resolution: int, refine: str, vertices: np.ndarray) -> UVLayout:
    layout = UVLayout.from_template(template, resolution, refine=refine)
    layout.fit_scale(vertices[None])
    return layout


def _stitched_gap(layout: UVLayout, vertices: np.ndarray) -> float:
    with torch.no_grad():
        maps = layout.to_map(torch.from_numpy(vertices)[None])
        return float(seam_gaps(layout.stitch(maps), layout).max())


def test_smooth_bake_is_near_exact_below_four_pixels_a_wedge():
    template = grid_template(10)
    vertices = _wrinkled(template)
    smooth = _bake(template, 32, "smooth", vertices)
    ratio = smooth.mask_flat.sum() / smooth.n_wedges
    assert 2.0 < ratio < 4.0  # the paper's regime, where auto used to keep the plain bake
    assert smooth.settings["refine_applied"] == "smooth"
    assert _round_trip(smooth, vertices).max() < 0.02
    assert _stitched_gap(smooth, vertices) < 0.02
    plain = _bake(template, 32, "none", vertices)  # the same case fails with the plain bake
    assert _round_trip(plain, vertices).mean() > 0.5
    assert _stitched_gap(plain, vertices) > 0.5


def test_smooth_bake_stays_bounded_where_exact_blows_up():
    """At about one pixel a wedge the reads conflict: the minimum-norm correction grows
    to hundreds of times the bake's weights, the smooth one stays small."""
    template = grid_template(16)
    vertices = _wrinkled(template)
    smooth = _bake(template, 32, "smooth", vertices)
    exact = _bake(template, 32, "exact", vertices)
    plain = _bake(template, 32, "none", vertices)
    assert np.abs(exact.phi.data).max() > 100.0
    assert np.abs(smooth.phi.data).max() < 3.0
    assert _round_trip(smooth, vertices).mean() < 0.5 * _round_trip(plain, vertices).mean()


def test_auto_picks_smooth_only_for_large_meshes_below_four_pixels_a_wedge():
    # The paper's sewn tshirt1 at R = 256 (23433 baked pixels, 10200 wedges) and skirt1.
    assert auto_refine(23433, 10200) == "smooth"
    assert auto_refine(33547, 10066) == "smooth"
    assert auto_refine(45000, 10568) == "exact"  # >= 4 pixels a wedge
    assert auto_refine(14800, 10568) == "none"  # below 2 (the real T-shirt at R = 128)
    # Small meshes keep the earlier choices (the demo's 64² and the smoke's 32² bakes).
    assert auto_refine(2763, 1738) == "lsq"
    assert auto_refine(510, 342) == "lsq"
    assert auto_refine(200, 342) == "none"


@pytest.mark.slow
@pytest.mark.shared
def test_smooth_bake_real_tshirt_r256(real_tshirt):
    template, aligned = _real_aligned(real_tshirt)  # millimetres
    layout = _bake(template, 256, "smooth", aligned)
    error = _round_trip(layout, aligned)
    assert error.mean() < 0.1 and np.percentile(error, 99) < 1.0
    assert _stitched_gap(layout, aligned) < 0.5
