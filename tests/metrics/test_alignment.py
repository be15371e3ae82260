"""Tests for ``ttp.metrics.alignment``: Umeyama similarity alignment and the aligned vertex error.

References: a numpy transcription of Umeyama (1991), ``scipy.linalg.orthogonal_procrustes``
(which allows reflections; the two agree whenever the best orthogonal matrix is a rotation),
brute-force loops, finite differences (``gradcheck``) and hand-made transforms.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from builders import random_rotations
from hypothesis import given
from hypothesis import strategies as st
from scipy.linalg import orthogonal_procrustes

from ttp.geometry import ShapeError
from ttp.metrics import SimilarityAlignment, aligned_vertex_error, similarity_align

F64 = torch.float64


def clouds(batch=4, n=20, *, dtype=F64, seed=0, noise=0.05):
    """Source points and a noisy similarity-transformed target; the true (s, R, t)."""
    g = torch.Generator().manual_seed(seed)
    source = torch.randn(batch, n, 3, generator=g, dtype=F64)
    rotation = random_rotations(batch, generator=g, dtype=F64)
    scale = 0.5 + torch.rand(batch, generator=g, dtype=F64)
    translation = torch.randn(batch, 3, generator=g, dtype=F64)
    target = scale[:, None, None] * source @ rotation.transpose(1, 2) + translation[:, None]
    target = target + noise * torch.randn(batch, n, 3, generator=g, dtype=F64)
    return source.to(dtype), target.to(dtype), (scale, rotation, translation)


def umeyama_numpy(x: np.ndarray, y: np.ndarray, w: np.ndarray | None = None):
    """Umeyama's closed form for one point set (numpy, float64)."""
    w = np.ones(len(x)) if w is None else w
    p = w / w.sum()
    mx, my = p @ x, p @ y
    xc, yc = x - mx, y - my
    cov = (yc * p[:, None]).T @ xc
    u, d, vt = np.linalg.svd(cov)
    s = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r = u @ s @ vt
    c = np.trace(np.diag(d) @ s) / (p @ (xc * xc).sum(1))
    return c, r, my - c * r @ mx


# ----------------------------------------------------------------------------------------------
# similarity_align values
# ----------------------------------------------------------------------------------------------


def test_recovers_exact_similarity(dtype, tol):
    source, target, (scale, rotation, translation) = clouds(dtype=dtype, noise=0.0)
    out = similarity_align(source, target)
    assert isinstance(out, SimilarityAlignment)
    atol = 1e-10 if dtype == F64 else 1e-4
    torch.testing.assert_close(out.scale, scale.to(dtype), atol=atol, rtol=0)
    torch.testing.assert_close(out.rotation, rotation.to(dtype), atol=atol, rtol=0)
    torch.testing.assert_close(out.translation, translation.to(dtype), atol=atol, rtol=0)
    torch.testing.assert_close(out.aligned, target, atol=atol, rtol=0)


@pytest.mark.parametrize("weighted", [False, True], ids=["unweighted", "weighted"])
def test_matches_numpy_umeyama(weighted):
    source, target, _ = clouds(seed=1, noise=0.3)
    weights = torch.rand(source.shape[:2], generator=torch.Generator().manual_seed(9), dtype=F64)
    out = similarity_align(source, target, weights if weighted else None)
    for b in range(source.shape[0]):
        w = weights[b].numpy() if weighted else None
        c, r, t = umeyama_numpy(source[b].numpy(), target[b].numpy(), w)
        np.testing.assert_allclose(out.scale[b].item(), c, rtol=1e-12)
        np.testing.assert_allclose(out.rotation[b].numpy(), r, atol=1e-12)
        np.testing.assert_allclose(out.translation[b].numpy(), t, atol=1e-12)
        aligned = c * source[b].numpy() @ r.T + t
        np.testing.assert_allclose(out.aligned[b].numpy(), aligned, atol=1e-12)


def test_rotation_matches_scipy_procrustes():
    source, target, _ = clouds(seed=2, noise=0.1)
    out = similarity_align(source, target)
    for b in range(source.shape[0]):
        xc = source[b].numpy() - source[b].numpy().mean(0)
        yc = target[b].numpy() - target[b].numpy().mean(0)
        q, _ = orthogonal_procrustes(xc, yc)  # xc @ q ~ yc, so R = q.T
        np.testing.assert_allclose(out.rotation[b].numpy(), q.T, atol=1e-12)


@given(
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(1e-3, 1e3),
    offset=st.floats(-1e3, 1e3),
)
def test_property_recovers_any_similarity(seed, scale, offset):
    g = torch.Generator().manual_seed(seed)
    source = torch.randn(1, 6, 3, generator=g, dtype=F64)
    rotation = random_rotations(1, generator=g, dtype=F64)
    target = scale * source @ rotation.transpose(1, 2) + offset
    out = similarity_align(source, target)
    np.testing.assert_allclose(out.scale.item(), scale, rtol=1e-9)
    np.testing.assert_allclose(out.rotation.numpy(), rotation.numpy(), atol=1e-9)
    np.testing.assert_allclose(
        out.aligned.numpy(), target.numpy(), atol=1e-9 * (scale + abs(offset))
    )


def test_reflection_is_excluded():
    """A mirrored target: the best orthogonal map is a reflection; the rotation is proper."""
    source, _, _ = clouds(batch=2, seed=3)
    target = source * torch.tensor([1.0, 1.0, -1.0], dtype=F64)
    out = similarity_align(source, target)
    np.testing.assert_allclose(torch.linalg.det(out.rotation).numpy(), 1.0, atol=1e-12)
    assert (out.scale > 0).all() and (out.scale < 1).all()


def test_unpacks_as_tuple_and_batched_equals_looped(dtype, tol):
    source, target, _ = clouds(dtype=dtype, seed=4, noise=0.2)
    aligned, scale, rotation, translation = similarity_align(source, target)
    for b in range(source.shape[0]):
        one = similarity_align(source[b : b + 1], target[b : b + 1])
        torch.testing.assert_close(one.aligned[0], aligned[b], **tol)
        torch.testing.assert_close(one.scale[0], scale[b], **tol)
        torch.testing.assert_close(one.rotation[0], rotation[b], **tol)
        torch.testing.assert_close(one.translation[0], translation[b], **tol)


def test_zero_weights_ignore_points():
    source, target, _ = clouds(batch=1, n=12, seed=5, noise=0.0)
    corrupted = target.clone()
    corrupted[:, 8:] = 100.0
    weights = torch.ones(1, 12, dtype=F64)
    weights[:, 8:] = 0.0
    out = similarity_align(source, corrupted, weights)
    torch.testing.assert_close(out.aligned[:, :8], target[:, :8])


# ----------------------------------------------------------------------------------------------
# gradients and degenerate inputs
# ----------------------------------------------------------------------------------------------


def test_gradcheck():
    source, target, _ = clouds(batch=2, n=6, seed=6, noise=0.2)
    weights = torch.rand(2, 6, generator=torch.Generator().manual_seed(1), dtype=F64) + 0.1
    inputs = (source.requires_grad_(), target.requires_grad_(), weights.requires_grad_())
    assert torch.autograd.gradcheck(lambda *a: tuple(similarity_align(*a)), inputs)
    assert torch.autograd.gradcheck(lambda x, y: aligned_vertex_error(x, y), inputs[:2])


@pytest.mark.parametrize(
    "case", ["source_equal", "target_equal", "both_equal", "both_zero", "zero_weight", "collinear"]
)
def test_degenerate_inputs_are_finite(case, dtype):
    source, target, _ = clouds(batch=2, n=8, dtype=dtype, seed=7)
    weights = torch.ones(2, 8, dtype=dtype)
    if case in ("source_equal", "both_equal"):
        source = torch.full_like(source, 0.7)
    if case in ("target_equal", "both_equal"):
        target = torch.full_like(target, -0.3)
    if case == "both_zero":
        source, target = torch.zeros_like(source), torch.zeros_like(target)
    if case == "zero_weight":
        weights = torch.zeros_like(weights)
    if case == "collinear":
        line = torch.linspace(-1, 1, 8, dtype=dtype)[None, :, None] * torch.ones(
            2, 1, 3, dtype=dtype
        )
        source, target = line, 2.0 * line
    source, target, weights = (t.clone().requires_grad_() for t in (source, target, weights))
    out = similarity_align(source, target, weights)
    for value in out:
        assert torch.isfinite(value).all(), case
    loss = sum(v.sum() for v in out) + aligned_vertex_error(source, target).sum()
    grads = torch.autograd.grad(loss, (source, target, weights))
    for grad in grads:
        assert torch.isfinite(grad).all(), case
    np.testing.assert_allclose(
        torch.linalg.det(out.rotation.detach()).double().numpy(), 1.0, atol=1e-5
    )
    if case in ("source_equal", "both_equal"):
        assert (out.scale == 1).all()
        centroid = target.detach().mean(dim=1, keepdim=True).expand_as(target)
        torch.testing.assert_close(out.aligned.detach(), centroid)
    if case == "target_equal":
        assert (out.scale.detach().abs() < 1e-5).all()
    if case == "collinear":
        torch.testing.assert_close(out.aligned.detach(), target.detach())


# ----------------------------------------------------------------------------------------------
# aligned_vertex_error
# ----------------------------------------------------------------------------------------------


def test_aligned_vertex_error_values(dtype, tol):
    source, target, _ = clouds(dtype=dtype, seed=8, noise=0.0)
    limit = 1e-10 if dtype == F64 else 1e-4
    assert (aligned_vertex_error(source, target) < limit).all()
    source, target, _ = clouds(dtype=dtype, seed=8, noise=0.1)
    error = aligned_vertex_error(source, target)
    aligned = similarity_align(source, target).aligned
    looped = torch.stack(
        [
            torch.stack([torch.linalg.norm(aligned[b, i] - target[b, i]) for i in range(20)]).mean()
            for b in range(4)
        ]
    )
    assert error.shape == (4,) and error.dtype == dtype
    torch.testing.assert_close(error, looped, **tol)
    torch.testing.assert_close(aligned_vertex_error(source, target, unit=2.0), error / 2, **tol)
    unit = torch.tensor([1.0, 2.0, 4.0, 8.0], dtype=dtype)
    torch.testing.assert_close(aligned_vertex_error(source, target, unit=unit), error / unit, **tol)
    torch.testing.assert_close(
        aligned_vertex_error(source, target, unit=torch.tensor(2.0, dtype=dtype)), error / 2, **tol
    )


def test_perfect_alignment_has_finite_gradient():
    source, _, _ = clouds(batch=2, seed=9)
    verts = source.clone().requires_grad_()
    (grad,) = torch.autograd.grad(aligned_vertex_error(verts, source).sum(), verts)
    assert torch.isfinite(grad).all()


# ----------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------


def test_errors():
    x = torch.zeros(2, 5, 3)
    with pytest.raises(ShapeError, match=r"source: expected shape \(B, N, 3\), got \(5, 3\)"):
        similarity_align(torch.zeros(5, 3), torch.zeros(5, 3))
    with pytest.raises(ShapeError, match=r"target: expected shape \(B, N, 3\) with B=2, N=5"):
        similarity_align(x, torch.zeros(2, 4, 3))
    with pytest.raises(TypeError, match=r"target: expected dtype torch\.float32 like source"):
        similarity_align(x, x.double())
    with pytest.raises(ShapeError, match=r"weights: expected shape \(B, N\) with B=2, N=5"):
        similarity_align(x, x, torch.ones(2, 4))
    with pytest.raises(TypeError, match=r"weights: expected dtype torch\.float32 like source"):
        similarity_align(x, x, torch.ones(2, 5, dtype=F64))
    with pytest.raises(ShapeError, match=r"verts: expected shape \(B, N, 3\), got \(2, 5, 2\)"):
        aligned_vertex_error(torch.zeros(2, 5, 2), x)
    with pytest.raises(TypeError, match=r"target: expected dtype torch\.float32 like verts"):
        aligned_vertex_error(x, x.double())
    with pytest.raises(ShapeError, match=r"unit: expected shape \(B,\) with B=2, got \(3,\)"):
        aligned_vertex_error(x, x, unit=torch.ones(3))
    with pytest.raises(TypeError, match=r"unit: expected dtype torch\.float32 like verts"):
        aligned_vertex_error(x, x, unit=torch.ones(2, dtype=F64))
    with pytest.raises(TypeError, match="unit: expected a float, a tensor or None, got str"):
        aligned_vertex_error(x, x, unit="1")
