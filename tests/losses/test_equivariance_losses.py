"""Tests for ttp.losses.equivariance.

References: kornia itself (``RandomAffine``'s warped images and ``transform_matrix``,
``kornia.geometry.linalg.transform_points`` on pixel coordinates), a bright dot whose warped
position is measured on the image, CMR's quaternion flip ``(w, x, -y, -z)``, finite
differences.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from builders import random_rotations, rotations_at
from hypothesis import given
from hypothesis import strategies as st
from kornia.augmentation import RandomAffine
from kornia.geometry.linalg import transform_points
from loss_builders import random_points2d
from torch.autograd import gradcheck

from ttp.geometry import (
    ShapeError,
    matrix_to_quaternion,
    quaternion_to_matrix,
    so3_exp,
)
from ttp.losses import (
    AffineWarp,
    camera_flip_loss,
    equivariance_loss,
    pixel_matrix_to_ndc,
    random_affine_matrices,
    random_affine_ndc,
    warp_affine_ndc,
)


def ndc_from_pixels(pixels: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(..., 2) pixel coordinates (pixel centre j at j) to NDC, align_corners=False."""
    size = pixels.new_tensor([width, height])
    return (2 * pixels + 1) / size - 1


def apply(matrix: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    return points @ matrix[:, :2, :2].transpose(-1, -2) + matrix[:, None, :2, 2]


def dot_image(centres: torch.Tensor, height: int, width: int, sigma: float = 1.2) -> torch.Tensor:
    """(B, 1, H, W) a Gaussian dot of ``sigma`` pixels at each NDC centre (B, 2)."""
    xs = torch.arange(width, dtype=centres.dtype)
    ys = torch.arange(height, dtype=centres.dtype)
    px = ((centres[:, 0] + 1) * width - 1) / 2
    py = ((centres[:, 1] + 1) * height - 1) / 2
    gx = torch.exp(-((xs[None] - px[:, None]) ** 2) / (2 * sigma**2))
    gy = torch.exp(-((ys[None] - py[:, None]) ** 2) / (2 * sigma**2))
    return (gy[:, :, None] * gx[:, None, :])[:, None]


def centroid_ndc(images: torch.Tensor) -> torch.Tensor:
    """(B, 2) intensity centroid of (B, 1, H, W) images, NDC."""
    _, _, height, width = images.shape
    xs = (2 * torch.arange(width, dtype=images.dtype) + 1) / width - 1
    ys = (2 * torch.arange(height, dtype=images.dtype) + 1) / height - 1
    w = images[:, 0]
    total = w.sum((1, 2))
    return torch.stack(
        ((w * xs[None, None]).sum((1, 2)) / total, (w * ys[None, :, None]).sum((1, 2)) / total), -1
    )


# ---------------------------------------------------------------------------------------------
# pixel_matrix_to_ndc, warp_affine_ndc


@pytest.mark.parametrize("size", [(16, 16), (12, 20)])
def test_pixel_matrix_to_ndc_agrees_with_kornia_points(size, generator):
    height, width = size
    aug = RandomAffine(40.0, translate=(0.15, 0.15), scale=(0.7, 1.2), p=1.0)
    torch.manual_seed(0)
    aug(torch.zeros(4, 1, height, width, dtype=torch.float64))
    pixel = aug.transform_matrix
    pixels = torch.rand(4, 10, 2, generator=generator, dtype=torch.float64) * 20 - 2
    moved = transform_points(pixel, pixels)
    ndc = pixel_matrix_to_ndc(pixel, height, width)
    expected = ndc_from_pixels(moved, height, width)
    torch.testing.assert_close(apply(ndc, ndc_from_pixels(pixels, height, width)), expected)


@given(
    height=st.integers(1, 300),
    width=st.integers(1, 300),
    entries=st.lists(st.floats(-5.0, 5.0, allow_nan=False), min_size=6, max_size=6),
)
def test_pixel_matrix_to_ndc_maps_pixel_centres(height, width, entries):
    """For any size and affine map, NDC(M p) = A NDC(p) at the pixel centres of the corners."""
    M = torch.eye(3, dtype=torch.float64)
    M[:2] = torch.tensor(entries, dtype=torch.float64).reshape(2, 3)
    corners = torch.tensor(
        [[0.0, 0.0], [width - 1, 0.0], [0.0, height - 1], [width - 1, height - 1]],
        dtype=torch.float64,
    )[None]
    A = pixel_matrix_to_ndc(M[None], height, width)
    expected = ndc_from_pixels(apply(M[None], corners), height, width)
    torch.testing.assert_close(apply(A, ndc_from_pixels(corners, height, width)), expected)


def test_pixel_matrix_to_ndc_identity_and_shift():
    eye = torch.eye(3).expand(2, 3, 3)
    torch.testing.assert_close(pixel_matrix_to_ndc(eye, 5, 7), eye)
    shift = torch.tensor([[[1.0, 0.0, 1.0], [0.0, 1.0, -2.0], [0.0, 0.0, 1.0]]])
    ndc = pixel_matrix_to_ndc(shift, 4, 8)
    torch.testing.assert_close(ndc[0, :2, 2], torch.tensor([0.25, -1.0]))


def test_warp_affine_ndc_identity_and_gradcheck(generator):
    images = torch.rand(2, 3, 5, 6, generator=generator, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
    torch.testing.assert_close(warp_affine_ndc(images, eye), images)
    angle = torch.tensor(0.3, dtype=torch.float64)
    A = torch.eye(3, dtype=torch.float64).repeat(2, 1, 1)
    A[:, :2, :2] = (
        0.9
        * torch.tensor(
            [[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]
        ).double()
    )
    A[:, :2, 2] = 0.1
    images.requires_grad_()
    assert gradcheck(lambda x: warp_affine_ndc(x, A), (images,))


def test_warp_affine_ndc_errors():
    images = torch.zeros(2, 3, 4, 4)
    with pytest.raises(ShapeError, match=r"matrix: expected shape \(B, 3, 3\) with B=2"):
        warp_affine_ndc(images, torch.eye(3)[None])
    with pytest.raises(ValueError, match="padding_mode: expected one of"):
        warp_affine_ndc(images, torch.eye(3).expand(2, 3, 3), padding_mode="fill")
    with pytest.raises(TypeError, match=r"matrix: expected a floating-point tensor"):
        warp_affine_ndc(images, torch.eye(3).long().expand(2, 3, 3))


# ---------------------------------------------------------------------------------------------
# random_affine_ndc


@pytest.mark.parametrize("size", [(32, 32), (24, 40)])
def test_warp_affine_ndc_redoes_kornias_random_affine(size, dtype):
    """kornia's RandomAffine images are warp_affine_ndc's with kornia's matrix in NDC."""
    height, width = size
    g = torch.Generator().manual_seed(1)
    images = torch.rand(3, 2, height, width, generator=g, dtype=torch.float64).to(dtype)
    aug = RandomAffine(40.0, translate=(0.15, 0.15), scale=(0.7, 1.2), p=1.0)
    torch.manual_seed(5)
    warped = aug(images)
    matrix = pixel_matrix_to_ndc(aug.transform_matrix.to(dtype), height, width)
    tol = {"atol": 1e-5, "rtol": 1e-5} if dtype == torch.float32 else {}
    torch.testing.assert_close(warp_affine_ndc(images, matrix), warped, **tol)


def test_random_affine_ndc_is_its_matrices_warped(dtype):
    images = torch.rand(3, 2, 20, 28, generator=torch.Generator().manual_seed(1)).to(dtype)
    out = random_affine_ndc(images, generator=torch.Generator().manual_seed(5))
    assert isinstance(out, AffineWarp)
    assert out.images.shape == images.shape and out.images.dtype == dtype
    matrix = random_affine_matrices(
        3, 20, 28, generator=torch.Generator().manual_seed(5), dtype=dtype
    )
    assert torch.equal(out.matrix, matrix)
    assert torch.equal(out.images, warp_affine_ndc(images, matrix))
    torch.testing.assert_close(
        out.matrix[:, 2], torch.tensor([0.0, 0.0, 1.0], dtype=dtype).expand(3, 3)
    )


def test_random_affine_matrices_zero_ranges_give_the_identity():
    identity = random_affine_matrices(2, 16, 16, scale=(1.0, 1.0), degrees=0.0, translate=0.0)
    torch.testing.assert_close(identity, torch.eye(3).expand(2, 3, 3))


@pytest.mark.parametrize("size", [(64, 64), (48, 80)])
def test_random_affine_moves_a_dot_where_the_matrix_says(size):
    height, width = size
    g = torch.Generator().manual_seed(2)
    centres = 0.5 * (2 * torch.rand(6, 2, generator=g, dtype=torch.float64) - 1)
    images = dot_image(centres, height, width)
    out = random_affine_ndc(images, generator=g)
    expected = apply(out.matrix, centres[:, None])[:, 0]
    found = centroid_ndc(out.images)
    # within a tenth of a pixel
    pixel = torch.tensor([2.0 / width, 2.0 / height], dtype=torch.float64)
    assert torch.all((found - expected).abs() < 0.1 * pixel), (found - expected) / pixel


def test_random_affine_parameter_ranges():
    images = torch.zeros(400, 1, 20, 30)
    out = random_affine_ndc(
        images, scale=(0.7, 1.2), degrees=40.0, translate=0.15, generator=torch.Generator()
    )
    # back to pixels: the linear part is a scaled rotation there
    n = torch.tensor([[2 / 30, 0, 1 / 30 - 1], [0, 2 / 20, 1 / 20 - 1], [0, 0, 1.0]])
    pixel = torch.linalg.inv(n) @ out.matrix @ n
    linear = pixel[:, :2, :2]
    scale = torch.linalg.det(linear).sqrt()
    angle = torch.rad2deg(torch.atan2(linear[:, 1, 0], linear[:, 0, 0]))
    assert scale.min() >= 0.7 - 1e-5 and scale.max() <= 1.2 + 1e-5
    assert scale.min() < 0.75 and scale.max() > 1.15  # the whole range is used
    assert angle.abs().max() <= 40 + 1e-4 and angle.abs().max() > 35
    # the image centre moves by the translation only: up to 0.15 W, 0.15 H pixels
    centre = torch.tensor([14.5, 9.5, 1.0])
    shift = (pixel @ centre)[:, :2] - centre[:2]
    assert shift[:, 0].abs().max() <= 0.15 * 30 + 1e-4 and shift[:, 1].abs().max() <= 3 + 1e-4
    assert shift[:, 0].abs().max() > 0.13 * 30


def test_random_affine_reproducible_and_leaves_the_global_rng_alone():
    images = torch.rand(2, 1, 8, 8, generator=torch.Generator().manual_seed(0))
    torch.manual_seed(123)
    before = torch.get_rng_state()
    one = random_affine_ndc(images, generator=torch.Generator().manual_seed(7))
    assert torch.equal(torch.get_rng_state(), before)
    two = random_affine_ndc(images, generator=torch.Generator().manual_seed(7))
    three = random_affine_ndc(images, generator=torch.Generator().manual_seed(8))
    assert torch.equal(one.matrix, two.matrix) and torch.equal(one.images, two.images)
    assert not torch.equal(one.matrix, three.matrix)


def test_random_affine_is_differentiable_in_the_images():
    images = torch.rand(2, 1, 8, 8, dtype=torch.float64, requires_grad=True)
    out = random_affine_ndc(images, generator=torch.Generator().manual_seed(0))
    out.images.sum().backward()
    assert images.grad is not None and torch.all(torch.isfinite(images.grad))


def test_random_affine_errors():
    images = torch.zeros(1, 1, 4, 4)
    with pytest.raises(ShapeError, match=r"images: expected shape \(B, C, H, W\)"):
        random_affine_ndc(torch.zeros(4, 4))
    with pytest.raises(ValueError, match="scale: expected"):
        random_affine_ndc(images, scale=(1.2, 0.7))
    with pytest.raises(ValueError, match="degrees: expected"):
        random_affine_ndc(images, degrees=-1.0)
    with pytest.raises(ValueError, match="translate: expected"):
        random_affine_ndc(images, translate=1.5)


# ---------------------------------------------------------------------------------------------
# equivariance_loss


def test_equivariance_zero_for_equivariant_points(dtype, generator):
    images = torch.zeros(3, 1, 16, 16, dtype=dtype)
    out = random_affine_ndc(images, generator=generator)
    u = random_points2d(3, 12, generator=generator, dtype=dtype)
    values = equivariance_loss(apply(out.matrix, u), u, out.matrix, reduction="none")
    assert values.shape == (3,) and values.dtype == dtype
    assert torch.all(values < 100 * torch.finfo(dtype).eps)


def test_equivariance_matches_numpy_and_gradcheck(generator):
    A = torch.eye(3, dtype=torch.float64).repeat(2, 1, 1)
    A[:, :2, :] += 0.2 * torch.randn(2, 2, 3, generator=generator, dtype=torch.float64)
    u = random_points2d(2, 6, generator=generator).requires_grad_()
    w = random_points2d(2, 6, generator=generator).requires_grad_()
    v = torch.rand(2, 6, generator=generator, dtype=torch.float64)
    values = equivariance_loss(w, u, A, v, reduction="none")
    target = np.einsum("bij,bnj->bni", A[:, :2, :2].numpy(), u.detach().numpy())
    target = target + A[:, None, :2, 2].numpy()
    d2 = ((w.detach().numpy() - target) ** 2).sum(-1)
    np.testing.assert_allclose(
        values.detach().numpy(), (v.numpy() * d2).sum(-1) / v.numpy().sum(-1)
    )
    A.requires_grad_()
    assert gradcheck(lambda a, b, m: equivariance_loss(a, b, m, v, reduction="none"), (w, u, A))


def test_equivariance_zero_visibility_is_zero_with_zero_gradients(generator):
    A = torch.eye(3, dtype=torch.float64)[None].repeat(1, 1, 1)
    u = random_points2d(1, 4, generator=generator).requires_grad_()
    w = random_points2d(1, 4, generator=generator).requires_grad_()
    loss = equivariance_loss(w, u, A, torch.zeros(1, 4, dtype=torch.float64))
    loss.backward()
    assert loss == 0 and torch.all(u.grad == 0) and torch.all(w.grad == 0)


def test_equivariance_errors():
    u = torch.zeros(2, 5, 2)
    with pytest.raises(ShapeError, match=r"points: expected shape \(B, N, 2\) with B=2, N=5"):
        equivariance_loss(u, torch.zeros(2, 4, 2), torch.eye(3).expand(2, 3, 3))
    with pytest.raises(ShapeError, match=r"matrix: expected shape \(B, 3, 3\)"):
        equivariance_loss(u, u, torch.eye(2).expand(2, 2, 2))


# ---------------------------------------------------------------------------------------------
# camera_flip_loss


def mirrored_by_quaternion(rotation: torch.Tensor) -> torch.Tensor:
    """CMR's flip of a camera quaternion, (w, x, y, z) -> (w, x, -y, -z)."""
    q = matrix_to_quaternion(rotation)
    return quaternion_to_matrix(q * q.new_tensor([1.0, 1.0, -1.0, -1.0]))


def test_camera_flip_zero_for_the_mirrored_camera(dtype, generator):
    R = random_rotations(5, generator=generator, dtype=dtype)
    values = camera_flip_loss(mirrored_by_quaternion(R), R, reduction="none")
    assert values.shape == (5,) and values.dtype == dtype
    assert torch.all(values < 1e-3 if dtype == torch.float32 else values < 1e-7)


@pytest.mark.parametrize("angle", [1e-3, 0.5, math.pi / 2, math.pi - 1e-3])
def test_camera_flip_is_the_geodesic_angle(angle, generator):
    R = random_rotations(3, generator=generator, dtype=torch.float64)
    offset = rotations_at([angle] * 3, generator=generator)
    values = camera_flip_loss(mirrored_by_quaternion(R) @ offset, R, reduction="none")
    torch.testing.assert_close(values, torch.full((3,), angle, dtype=torch.float64))


def test_camera_flip_gradcheck_and_finite_at_zero(generator):
    R = random_rotations(2, generator=generator, dtype=torch.float64)
    w = (0.3 * torch.randn(2, 3, generator=generator, dtype=torch.float64)).requires_grad_()
    assert gradcheck(lambda x: camera_flip_loss(so3_exp(x), R, reduction="none"), (w,))
    flipped = mirrored_by_quaternion(R).requires_grad_()
    camera_flip_loss(flipped, R).backward()
    assert torch.all(torch.isfinite(flipped.grad))


def test_camera_flip_errors():
    with pytest.raises(ShapeError, match=r"rotation: expected shape \(B, 3, 3\) with B=2"):
        camera_flip_loss(torch.eye(3).expand(2, 3, 3), torch.eye(3)[None])
    with pytest.raises(TypeError, match=r"rotation: expected a floating-point tensor"):
        camera_flip_loss(torch.eye(3)[None], torch.eye(3).long()[None])
