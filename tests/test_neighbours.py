"""The nearest-neighbour search of the learned stages against scipy's k-d tree."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from clothreg.neighbours import FixedPoints, chunked_knn, knn_indices, nearest_index

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def _clouds(seed: int, batch: int = 2, queries: int = 700, points: int = 300):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(batch, queries, 3)) * 80.0, rng.normal(size=(batch, points, 3)) * 80.0


def _kdtree(queries: np.ndarray, points: np.ndarray, k: int) -> np.ndarray:
    return np.stack([cKDTree(p).query(q, k=k)[1].reshape(len(q), k)
                     for q, p in zip(queries, points, strict=True)])


@pytest.mark.parametrize("k", [1, 7])
def test_brute_force_in_chunks_finds_the_kdtree_neighbours(k):
    queries, points = _clouds(k)
    expected = _kdtree(queries, points, k)
    # 2000 distances a chunk: three queries (of 2 x 300 points) at a time, a ragged last one.
    found = chunked_knn(torch.from_numpy(queries).float(), torch.from_numpy(points).float(), k,
                        chunk_elements=2000)
    assert found.dtype == torch.long and found.shape == (2, 700, k)
    np.testing.assert_array_equal(found.numpy(), _kdtree(queries.astype(np.float32),
                                                         points.astype(np.float32), k))
    # float32 inputs keep the float64 answer except where rounding made a near-tie flip.
    assert (found.numpy() == expected).mean() > 0.99


@pytest.mark.parametrize("k", [1, 5])
def test_knn_indices_are_the_kdtree_neighbours_with_or_without_a_batch(k):
    queries, points = _clouds(10 + k)
    expected = _kdtree(queries, points, k)
    found = knn_indices(torch.from_numpy(queries), torch.from_numpy(points), k)
    np.testing.assert_array_equal(found.numpy(), expected)
    single = knn_indices(torch.from_numpy(queries[0]), torch.from_numpy(points[0]), k)
    np.testing.assert_array_equal(single.numpy(), expected[0])
    np.testing.assert_array_equal(nearest_index(torch.from_numpy(queries),
                                                torch.from_numpy(points)).numpy(),
                                  expected[..., 0])


def test_fixed_points_answer_as_a_fresh_search_for_every_query():
    queries, points = (torch.from_numpy(a).float() for a in _clouds(4))
    index = FixedPoints(points)
    for shift in (0.0, 25.0):  # the queries move, the points stay
        moved = queries + shift
        found = index.nearest(moved)
        assert found.dtype == torch.long and found.shape == (2, 700)
        assert torch.equal(found, nearest_index(moved, points))


def test_search_carries_no_gradient_and_refuses_bad_shapes():
    queries, points = (torch.from_numpy(a).requires_grad_(True) for a in _clouds(3))
    assert not nearest_index(queries, points).requires_grad
    assert not chunked_knn(queries, points, 2).requires_grad
    with pytest.raises(ValueError, match="k=301 for 300 points"):
        knn_indices(queries, points, 301)
    with pytest.raises(ValueError, match="batch shapes"):
        knn_indices(queries[0], points, 1)


@CUDA
@pytest.mark.parametrize("k", [1, 6])
def test_cuda_search_is_the_cpu_search(k):
    queries, points = (torch.from_numpy(a) for a in _clouds(20 + k, queries=5000,
                                                             points=4000))
    on_cpu = knn_indices(queries, points, k)
    on_cuda = knn_indices(queries.cuda(), points.cuda(), k)
    assert on_cuda.device.type == "cuda"
    torch.testing.assert_close(on_cuda.cpu(), on_cpu, rtol=0, atol=0)
