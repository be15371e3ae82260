"""Tests for ttp.losses.correspondence (cycle, visibility, keypoint reprojection).

References: numpy formulas written out here, ``torch.nn.BCELoss``, finite differences.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from loss_builders import random_points2d
from torch.autograd import gradcheck

from ttp.geometry import ShapeError, WeakPerspectiveCamera, keypoint_matrix, random_rotation
from ttp.losses import cycle_loss, keypoint_reprojection_loss, visibility_loss


def as_np(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().double().numpy()


def rtol_for(dtype: torch.dtype) -> float:
    return 1e-5 if dtype == torch.float32 else 1e-12


# ---------------------------------------------------------------------------------------------
# cycle_loss


def test_cycle_matches_numpy(dtype, device, generator):
    u = random_points2d(3, 11, generator=generator, dtype=dtype).to(device)
    p = random_points2d(3, 11, generator=generator, dtype=dtype).to(device)
    v = torch.rand(3, 11, generator=generator, dtype=torch.float64).to(device=device, dtype=dtype)
    d2 = ((as_np(u) - as_np(p)) ** 2).sum(-1)
    plain = cycle_loss(u, p, reduction="none")
    weighted = cycle_loss(u, p, v, reduction="none")
    assert plain.dtype == dtype and plain.device == device and plain.shape == (3,)
    np.testing.assert_allclose(as_np(plain), d2.mean(-1), rtol=rtol_for(dtype))
    ref = (as_np(v) * d2).sum(-1) / as_np(v).sum(-1)
    np.testing.assert_allclose(as_np(weighted), ref, rtol=rtol_for(dtype))


def test_cycle_zero_for_the_solver_projection(generator):
    R = random_rotation(2, generator=generator, dtype=torch.float64)
    cam = WeakPerspectiveCamera(R, torch.zeros(2, 2, dtype=torch.float64), torch.ones(2).double())
    X = torch.randn(2, 7, 3, generator=generator, dtype=torch.float64)
    u = cam.project(X)
    assert cycle_loss(u, cam.project(X)) == 0


def test_cycle_gradcheck(generator):
    u = random_points2d(2, 5, generator=generator).requires_grad_()
    p = random_points2d(2, 5, generator=generator).requires_grad_()
    v = torch.rand(2, 5, generator=generator, dtype=torch.float64).requires_grad_()
    assert gradcheck(lambda a, b, c: cycle_loss(a, b, c, reduction="none"), (u, p, v))


def test_cycle_zero_visibility_is_zero_with_zero_gradients(generator):
    u = random_points2d(2, 5, generator=generator).requires_grad_()
    p = random_points2d(2, 5, generator=generator).requires_grad_()
    v = torch.zeros(2, 5, dtype=torch.float64)
    v[1] = 1.0
    v.requires_grad_()
    values = cycle_loss(u, p, v, reduction="none")
    values[0].backward()
    assert values[0] == 0
    for x in (u, p, v):
        assert torch.all(x.grad == 0)


def test_cycle_errors():
    u = torch.zeros(2, 5, 2)
    with pytest.raises(ShapeError, match=r"projected: expected shape \(B, N, 2\) with B=2, N=5"):
        cycle_loss(u, torch.zeros(2, 4, 2))
    with pytest.raises(ShapeError, match=r"visibility: expected shape \(B, N\)"):
        cycle_loss(u, u, torch.zeros(2, 5, 1))
    with pytest.raises(TypeError, match=r"projected: expected a floating-point tensor"):
        cycle_loss(u, u.long())


# ---------------------------------------------------------------------------------------------
# visibility_loss


def test_visibility_matches_bce(dtype, device, generator):
    v = torch.rand(3, 9, generator=generator, dtype=torch.float64).to(device=device, dtype=dtype)
    z = (torch.rand(3, 9, generator=generator) > 0.5).to(device=device, dtype=dtype)
    values = visibility_loss(v, z, reduction="none")
    assert values.shape == (3,) and values.dtype == dtype and values.device == device
    vn, zn = as_np(v), as_np(z)
    ref = -(zn * np.log(vn) + (1 - zn) * np.log(1 - vn)).mean(-1)
    np.testing.assert_allclose(as_np(values), ref, rtol=rtol_for(dtype))
    torch.testing.assert_close(visibility_loss(v, z), torch.nn.BCELoss()(v, z))


def test_visibility_target_cast_and_no_gradient(generator):
    v = torch.rand(2, 6, generator=generator, dtype=torch.float64).requires_grad_()
    z = torch.rand(2, 6, generator=generator, dtype=torch.float32).requires_grad_()
    loss = visibility_loss(v, z)
    assert loss.dtype == torch.float64
    loss.backward()
    assert z.grad is None


def test_visibility_confident_mistake_is_finite():
    v = torch.tensor([[0.0, 1.0]], dtype=torch.float64, requires_grad=True)
    loss = visibility_loss(v, torch.tensor([[1.0, 0.0]], dtype=torch.float64))
    loss.backward()
    assert loss == 100 and torch.all(torch.isfinite(v.grad))


def test_visibility_gradcheck(generator):
    v = (0.1 + 0.8 * torch.rand(2, 5, generator=generator, dtype=torch.float64)).requires_grad_()
    z = torch.rand(2, 5, generator=generator, dtype=torch.float64)
    assert gradcheck(lambda x: visibility_loss(x, z, reduction="none"), (v,))


def test_visibility_errors():
    with pytest.raises(ShapeError, match=r"target: expected shape \(B, N\) with B=2, N=3"):
        visibility_loss(torch.zeros(2, 3), torch.zeros(2, 4))
    with pytest.raises(TypeError, match="target: expected a floating-point tensor"):
        visibility_loss(torch.zeros(2, 3), torch.zeros(2, 3, dtype=torch.int64))


# ---------------------------------------------------------------------------------------------
# keypoint_reprojection_loss


def test_keypoint_matches_numpy(dtype, device, generator):
    K = keypoint_matrix([0, [1, 2], [3, 4, 5], 6], 8, dtype=dtype, device=device)
    u = random_points2d(3, 8, generator=generator, dtype=dtype).to(device)
    y = random_points2d(3, 4, generator=generator, dtype=dtype).to(device)
    v = torch.tensor([[1, 1, 0, 1], [0, 0, 0, 1], [1, 1, 1, 1]], dtype=dtype, device=device)
    values = keypoint_reprojection_loss(u, y, K, v, reduction="none")
    assert values.shape == (3,) and values.dtype == dtype and values.device == device
    pred = np.einsum("pn,bnd->bpd", as_np(K), as_np(u))
    l1 = np.abs(pred - as_np(y)).sum(-1)
    ref = (as_np(v) * l1).sum(-1) / as_np(v).sum(-1)
    np.testing.assert_allclose(as_np(values), ref, rtol=rtol_for(dtype))
    all_visible = keypoint_reprojection_loss(u, y, K, reduction="none")
    np.testing.assert_allclose(as_np(all_visible), l1.mean(-1), rtol=rtol_for(dtype))


def test_keypoint_projection_commutes(generator):
    """K applied to projected vertices equals the projection of the 3D keypoints K X."""
    K = keypoint_matrix([0, [1, 2]], 5, dtype=torch.float64)
    X = torch.randn(2, 5, 3, generator=generator, dtype=torch.float64)
    R = random_rotation(2, generator=generator, dtype=torch.float64)
    cam = WeakPerspectiveCamera(R, torch.randn(2, 2, dtype=torch.float64), torch.ones(2).double())
    keypoints = cam.project(torch.einsum("pn,bnd->bpd", K, X))
    assert keypoint_reprojection_loss(cam.project(X), keypoints, K) < 1e-12


def test_keypoint_gradcheck(generator):
    K = keypoint_matrix([0, [1, 2]], 4, dtype=torch.float64)
    u = random_points2d(2, 4, generator=generator).requires_grad_()
    y = random_points2d(2, 2, generator=generator)
    v = torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=torch.float64)
    assert gradcheck(lambda x: keypoint_reprojection_loss(x, y, K, v, reduction="none"), (u,))


def test_keypoint_no_visible_is_zero_with_zero_gradient(generator):
    K = keypoint_matrix([0, 1], 3, dtype=torch.float64)
    u = random_points2d(2, 3, generator=generator).requires_grad_()
    y = random_points2d(2, 2, generator=generator)
    loss = keypoint_reprojection_loss(u, y, K, torch.zeros(2, 2, dtype=torch.float64))
    loss.backward()
    assert loss == 0 and torch.all(u.grad == 0)


def test_keypoint_errors():
    K = torch.zeros(4, 8)
    u, y = torch.zeros(2, 8, 2), torch.zeros(2, 4, 2)
    with pytest.raises(ShapeError, match=r"keypoint_matrix: expected shape \(P, N\) with N=8, P=4"):
        keypoint_reprojection_loss(u, y, torch.zeros(4, 7))
    with pytest.raises(ShapeError, match=r"keypoints: expected shape \(B, P, 2\)"):
        keypoint_reprojection_loss(u, torch.zeros(2, 4, 3), K)
    with pytest.raises(ShapeError, match=r"visibility: expected shape \(B, P\)"):
        keypoint_reprojection_loss(u, y, K, torch.zeros(2, 8))
