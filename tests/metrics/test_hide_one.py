"""The hide-one-keypoint protocol and the 2D similarity: against a least-squares reference,
brute-force PCK, and known layouts."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ttp.metrics import (
    hide_one_pck,
    hide_one_predictions,
    hide_one_queries,
    procrustes_mean_2d,
    similarity_align_2d,
)


def _similarity_lstsq(x: np.ndarray, y: np.ndarray, w: np.ndarray, mirror: bool) -> np.ndarray:
    """The weighted least-squares similarity (y = [[a, -b], [b, a]] x' + t), x' = x mirrored
    in its first coordinate when ``mirror``, by a 4-unknown linear solve."""
    xs = x * np.array([1.0, -1.0]) if mirror else x  # conjugation negates the imaginary part
    rows, rhs = [], []
    for (p, q), (u, v), weight in zip(xs, y, w, strict=True):
        s = math.sqrt(weight)
        rows += [[s * p, -s * q, s, 0.0], [s * q, s * p, 0.0, s]]
        rhs += [s * u, s * v]
    a, b, tx, ty = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    return xs @ np.array([[a, b], [-b, a]]) + [tx, ty]


@pytest.mark.parametrize("allow_mirror", [False, True])
def test_similarity_2d_matches_least_squares(allow_mirror):
    g = np.random.default_rng(0)
    for _ in range(10):
        x = g.normal(size=(9, 2))
        y = g.normal(size=(9, 2))
        w = g.uniform(size=9) * (g.uniform(size=9) > 0.2)
        fit = similarity_align_2d(
            torch.as_tensor(x)[None], torch.as_tensor(y)[None], torch.as_tensor(w)[None],
            allow_mirror=allow_mirror,
        )  # fmt: skip
        moved = fit.apply(torch.as_tensor(x)[None])[0].numpy()
        candidates = [_similarity_lstsq(x, y, w, False)]
        if allow_mirror:
            candidates.append(_similarity_lstsq(x, y, w, True))
        costs = [(w * ((c - y) ** 2).sum(-1)).sum() for c in candidates]
        np.testing.assert_allclose(moved, candidates[int(np.argmin(costs))], atol=1e-10)


def test_similarity_2d_recovers_a_mirrored_copy():
    x = torch.randn(3, 7, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    y = 1.7 * x * torch.tensor([-1.0, 1.0], dtype=torch.float64) + 0.3
    fit = similarity_align_2d(x, y, allow_mirror=True)
    assert fit.mirror.all()
    torch.testing.assert_close(fit.apply(x), y)
    assert not similarity_align_2d(x, y).mirror.any()


def test_queries_cover_every_visible_keypoint_of_eligible_images():
    v = torch.tensor([[1.0, 1, 1, 0], [1, 0, 0, 0], [1, 1, 1, 1]])
    q = hide_one_queries(v, min_visible=3)
    assert q.image.tolist() == [0, 0, 0, 2, 2, 2, 2]
    assert q.keypoint.tolist() == [0, 1, 2, 0, 1, 2, 3]
    torch.testing.assert_close(q.remaining.sum(1), torch.tensor([2.0, 2, 2, 3, 3, 3, 3]))
    assert (q.remaining[torch.arange(7), q.keypoint] == 0).all()
    assert hide_one_queries(v.bool(), min_visible=3).image.tolist() == q.image.tolist()
    with pytest.raises(ValueError, match="min_visible"):
        hide_one_queries(v, min_visible=0)


def test_pck_against_a_brute_force_count():
    g = torch.Generator().manual_seed(2)
    points = torch.rand(30, 6, 2, generator=g, dtype=torch.float64) * 2 - 1
    v = (torch.rand(30, 6, generator=g) > 0.3).double()
    v[:, 5] = 0  # a keypoint never visible gets no queries
    queries = hide_one_queries(v, min_visible=3)
    noise = 0.25 * torch.randn(len(queries.image), 2, generator=g, dtype=torch.float64)
    predicted = points[queries.image, queries.keypoint] + noise
    result = hide_one_pck(predicted, points, queries, 2.0, (0.1, 0.15))
    error = noise.norm(dim=-1) / 2.0
    for t, threshold in enumerate((0.1, 0.15)):
        per = [float((error[queries.keypoint == k] < threshold).double().mean()) for k in range(5)]
        torch.testing.assert_close(result.per_keypoint[t, :5], torch.tensor(per).double())
        assert float(result.pck[t]) == pytest.approx(np.mean(per))
    assert result.queried.tolist() == [True] * 5 + [False]


def test_predictions_are_the_same_in_chunks():
    g = torch.Generator().manual_seed(3)
    points = torch.rand(12, 5, 2, generator=g, dtype=torch.float64)
    v = torch.ones(12, 5, dtype=torch.float64)
    queries = hide_one_queries(v)

    def mean_of_visible(p, vis):  # predicts every keypoint as the visible ones' centroid
        centroid = (p * vis[..., None]).sum(1) / vis.sum(1)[:, None]
        return centroid[:, None].expand_as(p)

    whole = hide_one_predictions(mean_of_visible, points, queries)
    chunked = hide_one_predictions(mean_of_visible, points, queries, chunk_size=7)
    assert torch.equal(whole, chunked)
    expected = (points.sum(1)[queries.image] - points[queries.image, queries.keypoint]) / 4
    torch.testing.assert_close(whole, expected)


def test_procrustes_mean_recovers_a_layout_seen_through_similarities_and_mirrors():
    g = torch.Generator().manual_seed(4)
    layout = torch.randn(8, 2, generator=g, dtype=torch.float64)
    layout = layout - layout.mean(0)
    layout = layout / layout.square().sum(-1).mean().sqrt()
    n = 40
    angle = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
    scale = 0.5 + torch.rand(n, generator=g, dtype=torch.float64)
    a = torch.polar(scale, angle)
    z = torch.view_as_complex(layout.contiguous())[None].expand(n, 8)
    z = torch.where(torch.arange(n)[:, None] % 2 == 0, z, z.conj())  # half are mirror images
    points = torch.view_as_real(a[:, None] * z) + torch.rand(n, 1, 2, generator=g).double()
    v = (torch.rand(n, 8, generator=g) > 0.25).double()
    v[0] = 1.0
    mean = procrustes_mean_2d(points * v[..., None], v)
    fit = similarity_align_2d(mean[None], layout[None], allow_mirror=True)
    torch.testing.assert_close(fit.apply(mean[None])[0], layout, atol=1e-8, rtol=0)
    torch.testing.assert_close(fit.a.abs(), torch.ones(1, dtype=torch.float64))


def test_procrustes_mean_refuses_a_keypoint_never_visible():
    v = torch.ones(3, 4, dtype=torch.float64)
    v[:, 2] = 0
    with pytest.raises(ValueError, match="visibility"):
        procrustes_mean_2d(torch.zeros(3, 4, 2, dtype=torch.float64), v)


def test_bad_arguments_are_named():
    points = torch.zeros(2, 4, 2, dtype=torch.float64)
    none = hide_one_queries(torch.zeros(2, 4), min_visible=2)
    with pytest.raises(ValueError, match="queries"):
        hide_one_pck(points.new_zeros(0, 2), points, none, 2.0)
    with pytest.raises(TypeError, match="min_visible"):
        hide_one_queries(torch.ones(2, 4), min_visible=2.5)
    with pytest.raises(ValueError, match="visibility"):
        procrustes_mean_2d(points, torch.ones(3, 4, dtype=torch.float64))
