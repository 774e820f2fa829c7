"""Guided DDIM: guidance terms, the multi-stage schedule, and that guidance steers."""

from __future__ import annotations

import itertools

import pytest
import torch

from clothreg.prior.schedule import alpha_bar_at, alphas_cumprod, ddim_timesteps, predict_x0
from clothreg.registration.guidance import (
    MultiStageSchedule,
    PointToPlane,
    UnpickedTargets,
    VertexTargets,
    WeightedSum,
    coarse_targets,
    huber,
    sparse_keypoints,
    uncovered_plane_offsets,
)
from clothreg.registration.sampler import GuidanceSettings, guided_sample, guided_step

torch.manual_seed(0)


class IdentityLayout:
    """Maps [B, 3, V, 1] hold the vertex displacement directly (scale mm per unit)."""

    def __init__(self, mean: torch.Tensor, scale: float = 10.0) -> None:
        self.mean, self.scale = mean, scale

    def to_vertices(self, maps: torch.Tensor) -> torch.Tensor:
        return maps[..., 0].transpose(1, 2) * self.scale + self.mean

    def stitch(self, maps: torch.Tensor) -> torch.Tensor:
        return maps


class GaussianPrior:
    """Data x0 ~ N(mu, s² I): its optimal noise prediction is known in closed form."""

    def __init__(self, mu: torch.Tensor, s: float, layout: IdentityLayout,
                 network: torch.nn.Module | None = None) -> None:
        self.mu, self.s, self.layout, self.network = mu, s, layout, network
        self.alphas = alphas_cumprod()

    def timesteps(self, sample_steps=None):
        return ddim_timesteps(1000, sample_steps or 50)

    def alpha_bar(self, t):
        return alpha_bar_at(self.alphas, t)

    def eps(self, x_t, t):
        a = self.alpha_bar(t)
        eps = torch.sqrt(1 - a) * (x_t - torch.sqrt(a) * self.mu) / (a * self.s**2 + 1 - a)
        if self.network is not None:  # a network on top, to check gradients flow through it
            eps = eps + 0.1 * self.network(x_t)
        return eps


def make_case(n_vertices: int = 40, batch: int = 2):
    mean = torch.randn(n_vertices, 3) * 100.0
    layout = IdentityLayout(mean)
    mu = torch.zeros(1, 3, n_vertices, 1)
    truth = torch.randn(batch, 3, n_vertices, 1)  # plausible shapes under the prior
    return layout, mu, truth, layout.to_vertices(truth)


def test_huber_is_quadratic_then_linear():
    x = torch.tensor([0.5, 3.0, -3.0])
    assert torch.allclose(huber(x, 1.0), torch.tensor([0.125, 2.5, 2.5]))


def test_vertex_targets_and_keypoints():
    verts = torch.randn(2, 10, 3)
    assert torch.allclose(coarse_targets(verts).distance(verts), torch.zeros(2), atol=1e-5)
    moved = verts.clone()
    moved[:, 3] += torch.tensor([30.0, 40.0, 0.0])  # 50 mm off, Huber delta 10
    assert torch.allclose(coarse_targets(moved, delta=10.0).distance(verts),
                          torch.full((2,), 10.0 * (50.0 - 5.0)), atol=1e-3)
    keypoints = sparse_keypoints(moved[:, [0, 1]], torch.tensor([0, 1]))
    assert torch.allclose(keypoints.distance(verts), torch.zeros(2), atol=1e-5)


def test_point_to_plane_ignores_sliding_but_not_offsets():
    verts = torch.zeros(1, 4, 3)
    verts[0, :, 0] = torch.tensor([0.0, 10.0, 20.0, 30.0])
    normals = torch.tensor([[[0.0, 0.0, 1.0]]]).expand(1, 4, 3)
    slid = PointToPlane(verts + torch.tensor([2.0, 0.0, 0.0]), normals, delta=5.0)
    assert torch.allclose(slid.distance(verts), torch.zeros(1))
    lifted = PointToPlane(verts + torch.tensor([0.0, 0.0, 1.0]), normals, delta=5.0)
    assert torch.allclose(lifted.distance(verts), torch.full((1,), 4 * 0.5))


def _scan_and_a_stray_vertex():
    """A flat scan at z = 0 over x in [0, 30]; vertices 0-3 lie on it, vertex 4 hangs
    8 mm below the plane beyond the scan's end, so no scan point picks it."""
    points = torch.zeros(1, 31, 3)
    points[0, :, 0] = torch.arange(31.0)
    normals = torch.tensor([[[0.0, 0.0, 1.0]]]).expand(1, 31, 3)
    verts = torch.tensor([[[0.0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0], [60, 0, -8]]])
    return points, normals, verts


def test_uncovered_offsets_are_the_plane_offsets_of_unpicked_vertices_only():
    points, normals, verts = _scan_and_a_stray_vertex()
    picked = PointToPlane(points, normals)
    picked.distance(verts)
    scan_of_vertex = ((verts[:, :, None] - points[:, None]) ** 2).sum(-1).argmin(-1)
    offsets = uncovered_plane_offsets(verts, points, normals, picked._nearest, scan_of_vertex)
    assert torch.equal(offsets, torch.tensor([[0.0, 0.0, 0.0, 0.0, -8.0]]))


def test_uncovered_weight_pulls_an_unpicked_vertex_onto_the_scan_plane():
    points, normals, verts = _scan_and_a_stray_vertex()
    verts = verts.requires_grad_(True)
    plain = PointToPlane(points, normals, delta=2.0).distance(verts)
    (plain_grad,) = torch.autograd.grad(plain.sum(), verts)
    assert torch.equal(plain_grad[0, 4], torch.zeros(3))  # Eq. 7 alone: no pull on it
    pulled = PointToPlane(points, normals, delta=2.0, uncovered_weight=3.0).distance(verts)
    assert torch.allclose(pulled - plain, torch.full((1,), 3.0 * 2.0 * (8.0 - 1.0)))  # δ 2
    (grad,) = torch.autograd.grad(pulled.sum(), verts)
    assert grad[0, 4, 2] < 0 and torch.equal(grad[0, :4], plain_grad[0, :4])


def test_unpicked_targets_pull_only_the_vertices_no_scan_point_picks():
    points, normals, verts = _scan_and_a_stray_vertex()
    targets = verts + torch.tensor([0.0, 5.0, 0.0])  # every vertex 5 mm off its target
    scan = PointToPlane(points, normals, delta=2.0)
    verts = verts.requires_grad_(True)
    total = WeightedSum([scan, UnpickedTargets(VertexTargets(targets, 30.0), scan)],
                        [1.0, 0.5])
    distance = total.distance(verts)
    assert torch.allclose(distance - scan.distance(verts), torch.full((1,), 0.5 * 12.5))
    (grad,) = torch.autograd.grad(distance.sum(), verts)
    assert grad[0, 4, 1] < 0  # the unpicked vertex is pulled towards +y, its target
    assert torch.equal(grad[0, :4, 1], torch.zeros(4))  # the picked ones are not


def test_unpicked_targets_read_the_scan_terms_assignment_of_the_same_step():
    points, normals, verts = _scan_and_a_stray_vertex()
    scan = PointToPlane(points, normals)
    anchor = UnpickedTargets(VertexTargets(verts + 1.0), scan)
    with pytest.raises(RuntimeError, match="distance"):
        anchor.distance(verts)
    scan.distance(verts)
    moved = verts.clone()
    moved[0, 4] = points[0, 25]  # now the nearest vertex of scan points 23-27
    scan.distance(moved)
    assert torch.equal(scan.picked(5), torch.ones(1, 5, dtype=torch.bool))
    assert torch.equal(anchor.distance(moved), torch.zeros(1))


def test_unpicked_targets_of_sparse_keypoints_pull_their_own_unpicked_vertex():
    points, normals, verts = _scan_and_a_stray_vertex()
    scan = PointToPlane(points, normals)
    scan.distance(verts)
    keypoints = torch.tensor([1, 4])  # one picked vertex, and the stray one
    anchor = UnpickedTargets(sparse_keypoints(verts[:, keypoints] + 1.0, keypoints), scan)
    dense = UnpickedTargets(VertexTargets(verts + 1.0), scan)
    assert torch.allclose(anchor.distance(verts), dense.distance(verts))


def test_weighted_sum_composes_terms():
    verts = torch.randn(1, 5, 3)
    far = coarse_targets(verts + 1.0)
    total = WeightedSum([far, far], [1.0, 2.0]).distance(verts)
    assert torch.allclose(total, 3.0 * far.distance(verts))


def test_schedule_switches_at_tau():
    early, late = object(), object()
    schedule = MultiStageSchedule(early=early, late=late, tau=20)
    picked = [schedule.term_at(k) for k in range(50, 0, -1)]
    assert picked.count(early) == 30 and picked.count(late) == 20
    assert picked[0] is early and picked[-1] is late and schedule.final_term is late
    assert all(MultiStageSchedule(early, late, tau=50).term_at(k) is late for k in range(1, 51))


def test_one_guided_step_lowers_d_through_a_network():
    layout, mu, truth, target_verts = make_case()
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 1), torch.nn.Tanh(), torch.nn.Conv2d(8, 3, 1))
    prior = GaussianPrior(mu, 1.0, layout, network=net)
    term = coarse_targets(target_verts)
    t = 500
    x_t = torch.randn_like(truth)
    a = prior.alpha_bar(t)

    def d_of(x):
        with torch.no_grad():
            return term.distance(layout.to_vertices(predict_x0(x, prior.eps(x, t), a)))

    before = d_of(x_t)
    step = guided_step(prior, x_t, t, 480, term, rho=1e-3, normalize=False)
    assert torch.allclose(step.distance, before, rtol=1e-4)
    # Moving x_t along the guidance direction lowers d for every frame in the batch.
    x_t.requires_grad_(True)
    d = term.distance(layout.to_vertices(predict_x0(x_t, prior.eps(x_t, t), a)))
    (grad,) = torch.autograd.grad(d.sum(), x_t)
    assert (d_of(x_t.detach() - 1e-4 * grad) < before).all()


def test_guided_sampling_reaches_the_targets():
    layout, mu, truth, target_verts = make_case()
    prior = GaussianPrior(mu, 1.0, layout)
    noise = torch.randn_like(truth)
    settings = GuidanceSettings(sample_steps=50, rho=0.3, final_repeats=5)
    free = guided_sample(prior, MultiStageSchedule(coarse_targets(target_verts),
                                                   coarse_targets(target_verts), tau=0),
                         noise, GuidanceSettings(sample_steps=50, rho=0.0, final_repeats=0))
    guided = guided_sample(prior, MultiStageSchedule(coarse_targets(target_verts),
                                                     coarse_targets(target_verts), tau=20),
                           noise, settings)
    err_free = (layout.to_vertices(free) - target_verts).norm(dim=-1).mean()
    err_guided = (layout.to_vertices(guided) - target_verts).norm(dim=-1).mean()
    assert err_guided < 0.2 * err_free


def test_callback_sees_every_step_and_the_stage():
    layout, mu, truth, target_verts = make_case(batch=1)
    prior = GaussianPrior(mu, 1.0, layout)
    seen = []
    schedule = MultiStageSchedule(coarse_targets(target_verts),
                                  PointToPlane(target_verts, torch.zeros_like(target_verts)),
                                  tau=4)
    guided_sample(prior, schedule, torch.randn_like(truth),
                  GuidanceSettings(sample_steps=10, rho=0.1, final_repeats=0),
                  callback=lambda k, r: seen.append(k))
    assert seen == list(range(10, 0, -1))


def test_vertex_targets_type():
    assert isinstance(coarse_targets(torch.zeros(1, 2, 3)), VertexTargets)


def error_to_dense_targets(tau: int):
    """One case and noise; returns settings -> mean vertex error after guided sampling
    towards dense targets (both stages)."""
    layout, mu, truth, target_verts = make_case()
    prior = GaussianPrior(mu, 1.0, layout)
    noise = torch.randn_like(truth)
    schedule = MultiStageSchedule(coarse_targets(target_verts), coarse_targets(target_verts),
                                  tau=tau)

    def error(**settings) -> torch.Tensor:
        x = guided_sample(prior, schedule, noise, GuidanceSettings(**settings))
        return (layout.to_vertices(x) - target_verts).norm(dim=-1).mean()

    return error


def test_step_cap_keeps_a_too_large_step_on_the_manifold():
    error = error_to_dense_targets(tau=20)
    capped, uncapped = (error(sample_steps=50, rho=50.0, final_repeats=0, max_step_rms=cap)
                        for cap in (0.2, None))
    assert torch.isfinite(capped) and capped < 0.1 * uncapped


def test_late_step_size_applies_to_the_late_stage_and_final_repeats_only():
    layout, mu, truth, target_verts = make_case()
    prior = GaussianPrior(mu, 1.0, layout)
    noise = torch.randn_like(truth)
    early = coarse_targets(target_verts)
    late = coarse_targets(target_verts + 30.0)  # pulls elsewhere
    schedule = MultiStageSchedule(early, late, tau=10)
    base = GuidanceSettings(sample_steps=30, rho=0.3, final_repeats=3)
    same = guided_sample(prior, schedule, noise, base)
    explicit = guided_sample(prior, schedule, noise,
                             GuidanceSettings(sample_steps=30, rho=0.3, rho_late=0.3,
                                              final_repeats=3))
    torch.testing.assert_close(same, explicit)
    # A vanishing late step: the late terms no longer move the sample, so it ends nearer
    # the early targets than with the late stage at full strength.
    quiet = guided_sample(prior, schedule, noise,
                          GuidanceSettings(sample_steps=30, rho=0.3, rho_late=1e-9,
                                           final_repeats=3))

    def error(x):
        return (layout.to_vertices(x) - target_verts).norm(dim=-1).mean()

    assert error(quiet) < 0.5 * error(same)


def test_final_step_sizes_decay_geometrically_to_the_ratio():
    from clothreg.registration.sampler import final_step_sizes

    sizes = final_step_sizes(0.3, 5, 0.1)
    assert sizes[0] == 0.3 and abs(sizes[-1] - 0.03) < 1e-12
    ratios = [b / a for a, b in itertools.pairwise(sizes)]
    assert max(ratios) - min(ratios) < 1e-12 and ratios[0] < 1
    assert final_step_sizes(0.3, 4, 1.0) == [0.3] * 4
    assert final_step_sizes(0.3, 1, 0.1) == [0.3] and final_step_sizes(0.3, 0, 0.1) == []


def test_decaying_final_repeats_settle_nearer_the_targets():
    """The normalised step has a constant length, so constant-ρ repeats circle the fit;
    decaying ones settle (what lowers E_pt/E_ps on the demo's validation frames)."""
    error = error_to_dense_targets(tau=10)
    decaying, constant = (error(sample_steps=20, rho=0.3, final_repeats=30,
                                final_rho_ratio=ratio) for ratio in (0.05, 1.0))
    assert decaying < 0.8 * constant


def test_nearest_vertices_match_a_brute_force_search():
    from clothreg.registration.guidance import nearest_vertices

    points, vertices = torch.randn(3, 500, 3) * 50.0, torch.randn(3, 200, 3) * 50.0
    brute = ((points[:, :, None] - vertices[:, None]) ** 2).sum(-1).argmin(-1)
    found = nearest_vertices(points, vertices)
    assert found.dtype == torch.long and found.shape == (3, 500)
    assert torch.equal(found, brute)


def test_point_to_plane_keeps_its_correspondences_between_refreshes():
    # Two vertices on the x axis, a scan point above the first, its normal along x; then
    # the vertices swap places. A search on every call follows the swap (offset 0); a
    # search every third call keeps the old match, now 10 mm off along the normal, for
    # the two calls before its next search.
    points = torch.tensor([[[0.0, 0.0, 1.0]]])
    normals = torch.tensor([[[1.0, 0.0, 0.0]]])
    before = torch.tensor([[[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]])
    after = before.flip(1)
    every_call = PointToPlane(points, normals, delta=100.0)
    every_third = PointToPlane(points, normals, delta=100.0, correspondence_every=3)
    assert torch.allclose(every_call.distance(before), every_third.distance(before))
    assert torch.allclose(every_call.distance(after), torch.zeros(1))
    stale = [every_third.distance(after) for _ in range(2)]
    assert all(torch.allclose(d, torch.full((1,), 0.5 * 10.0**2)) for d in stale)
    assert torch.allclose(every_third.distance(after), torch.zeros(1))  # the third call


class SeamLayout(IdentityLayout):
    """Vertex 0 and 1 are the two wedges of one seam vertex: stitching averages them."""

    def stitch(self, maps: torch.Tensor) -> torch.Tensor:
        seam = maps[:, :, :2].mean(dim=2, keepdim=True)
        return torch.cat([seam, seam, maps[:, :, 2:]], dim=2)


def test_stitching_can_be_switched_off():
    layout = SeamLayout(torch.zeros(6, 3))
    prior = GaussianPrior(torch.zeros(1, 3, 6, 1), 1.0, layout)
    targets = torch.randn(1, 6, 3) * 10.0
    schedule = MultiStageSchedule(coarse_targets(targets), coarse_targets(targets), tau=0)
    noise = torch.randn(1, 3, 6, 1)
    gap = {}
    for stitch in (True, False):
        settings = GuidanceSettings(sample_steps=10, rho=0.3, final_repeats=2, stitch=stitch)
        x = guided_sample(prior, schedule, noise, settings)
        gap[stitch] = float((x[:, :, 0] - x[:, :, 1]).abs().max())
    assert gap[True] < 1e-6 < gap[False]



@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("uncovered_weight", [0.0, 10.0])
def test_point_to_plane_on_cuda_is_the_cpu_term(uncovered_weight):
    points, normals = torch.randn(2, 400, 3) * 50.0, torch.randn(2, 400, 3)
    vertices = torch.randn(2, 150, 3) * 50.0
    on_cpu = PointToPlane(points, normals, uncovered_weight=uncovered_weight).distance(vertices)
    on_cuda = PointToPlane(points.cuda(), normals.cuda(),
                           uncovered_weight=uncovered_weight).distance(vertices.cuda())
    torch.testing.assert_close(on_cuda.cpu(), on_cpu)
