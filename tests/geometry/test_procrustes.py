"""nearest_rotation and affine_to_weak_perspective against SciPy's Kabsch and polar
decomposition, with gradients, singular inputs and reflections."""

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.spatial.transform import Rotation

from ttp.geometry import (
    ShapeError,
    affine_to_weak_perspective,
    nearest_rotation,
    random_rotation,
)


def test_nearest_rotation_matches_scipy_kabsch():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(20, 10, 3, generator=g, dtype=torch.float64)
    b = torch.randn(20, 10, 3, generator=g, dtype=torch.float64)
    rotation = nearest_rotation(torch.einsum("bni,bnj->bij", a, b))  # min sum |a - R b|^2
    for k in range(20):
        reference, _ = Rotation.align_vectors(a[k].numpy(), b[k].numpy())
        np.testing.assert_allclose(rotation[k].numpy(), reference.as_matrix(), atol=1e-10)


def test_nearest_rotation_is_a_rotation_and_beats_others():
    g = torch.Generator().manual_seed(1)
    m = torch.randn(64, 3, 3, generator=g, dtype=torch.float64)
    r = nearest_rotation(m)
    eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
    torch.testing.assert_close(r @ r.transpose(-1, -2), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(64, dtype=torch.float64))
    others = random_rotation((64, 200), dtype=torch.float64, generator=g)  # (64, 200, 3, 3)
    best = (r - m).square().sum((-1, -2))
    assert bool(((others - m[:, None]).square().sum((-1, -2)) >= best[:, None] - 1e-12).all())


def test_allow_reflection_is_the_polar_factor():
    g = torch.Generator().manual_seed(2)
    m = torch.randn(8, 3, 3, generator=g, dtype=torch.float64)
    m[0] = -torch.eye(3, dtype=torch.float64)  # a reflection is its own nearest orthogonal
    q = nearest_rotation(m, allow_reflection=True)
    for k in range(8):
        polar, _ = scipy.linalg.polar(m[k].numpy())
        np.testing.assert_allclose(q[k].numpy(), polar, atol=1e-10)
    assert float(torch.linalg.det(nearest_rotation(m[:1]))) == pytest.approx(1.0)


def test_nearest_rotation_gradcheck_and_singular_gradient():
    g = torch.Generator().manual_seed(3)
    m = torch.randn(4, 3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(nearest_rotation, (m,))
    for singular in (torch.zeros(3, 3), torch.diag(torch.tensor([1.0, 0.0, 0.0]))):
        x = singular.double().requires_grad_()
        nearest_rotation(x).sum().backward()
        assert torch.isfinite(x.grad).all()


def test_affine_to_weak_perspective_recovers_scaled_rotations():
    rotation = random_rotation(16, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    scale = torch.linspace(0.1, 3.0, 16, dtype=torch.float64)
    found, found_scale = affine_to_weak_perspective(scale[:, None, None] * rotation[:, :2])
    torch.testing.assert_close(found, rotation, atol=1e-12, rtol=0)
    torch.testing.assert_close(found_scale, scale)


def test_affine_to_weak_perspective_rows_are_the_polar_factor():
    g = torch.Generator().manual_seed(5)
    affine = torch.randn(8, 2, 3, generator=g, dtype=torch.float64)
    rotation, scale = affine_to_weak_perspective(affine)
    for k in range(8):
        polar, _ = scipy.linalg.polar(affine[k].numpy(), side="left")
        np.testing.assert_allclose(rotation[k, :2].numpy(), polar, atol=1e-10)
        singular = np.linalg.svd(affine[k].numpy(), compute_uv=False)
        assert float(scale[k]) == pytest.approx(singular.mean())
    assert torch.allclose(torch.linalg.det(rotation), torch.ones(8, dtype=torch.float64))


@pytest.mark.parametrize(
    ("function", "bad"),
    [(nearest_rotation, torch.zeros(2, 3)), (affine_to_weak_perspective, torch.zeros(3, 3))],
)
def test_shapes_are_checked(function, bad):
    with pytest.raises(ShapeError):
        function(bad)
