"""Tests for ``ttp.metrics.rotation_error``. Reference: scipy's ``Rotation`` relative angle."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from builders import HARD_ANGLES, random_rotations, rotations_at
from scipy.spatial.transform import Rotation

from ttp.geometry import ShapeError
from ttp.metrics import rotation_error

F64 = torch.float64


def test_matches_scipy(dtype):
    g = torch.Generator().manual_seed(0)
    a = random_rotations(20, generator=g, dtype=F64)
    b = random_rotations(20, generator=g, dtype=F64)
    error = rotation_error(a.to(dtype), b.to(dtype))
    relative = Rotation.from_matrix(a.numpy()).inv() * Rotation.from_matrix(b.numpy())
    expected = np.degrees(relative.magnitude())
    assert error.shape == (20,) and error.dtype == dtype
    np.testing.assert_allclose(
        error.double().numpy(), expected, atol=1e-3 if dtype != F64 else 1e-9
    )
    np.testing.assert_allclose(
        rotation_error(a, b, degrees=False).numpy(), relative.magnitude(), atol=1e-12
    )


def test_hard_angles():
    g = torch.Generator().manual_seed(1)
    base = random_rotations(len(HARD_ANGLES), generator=g, dtype=F64)
    rotated = base @ rotations_at(HARD_ANGLES, generator=g)
    error = rotation_error(base, rotated, degrees=False)
    np.testing.assert_allclose(error.numpy(), HARD_ANGLES, atol=1e-9)
    assert rotation_error(base, rotated)[-1].item() == pytest.approx(180.0)


def test_symmetric_and_batched_equals_looped():
    g = torch.Generator().manual_seed(2)
    a, b = random_rotations(6, generator=g, dtype=F64), random_rotations(6, generator=g, dtype=F64)
    torch.testing.assert_close(rotation_error(a, b), rotation_error(b, a))
    looped = torch.cat([rotation_error(a[i : i + 1], b[i : i + 1]) for i in range(6)])
    torch.testing.assert_close(rotation_error(a, b), looped)


def test_finite_gradient_at_zero_and_pi():
    g = torch.Generator().manual_seed(3)
    base = random_rotations(2, generator=g, dtype=F64)
    target = base @ rotations_at([0.0, math.pi], generator=g)
    rotation = base.clone().requires_grad_()
    (grad,) = torch.autograd.grad(rotation_error(rotation, target).sum(), rotation)
    assert torch.isfinite(grad).all()


def test_errors():
    r = torch.eye(3).expand(2, 3, 3)
    with pytest.raises(ShapeError, match=r"rotation: expected shape \(B, 3, 3\), got \(3, 3\)"):
        rotation_error(torch.eye(3), torch.eye(3))
    with pytest.raises(ShapeError, match=r"target: expected shape \(B, 3, 3\) with B=2"):
        rotation_error(r, torch.eye(3).expand(3, 3, 3))
    with pytest.raises(TypeError, match=r"target: expected dtype torch\.float32 like rotation"):
        rotation_error(r, r.double())
