"""Tests for ttp.losses.silhouette.

References: brute-force numpy twins written here (every pixel against every object pixel for
the distance transform, a hand-written bilinear interpolation for the consistency term, every
mask pixel against every point for coverage), finite differences (gradcheck).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from loss_builders import ellipse_masks, random_points2d
from torch.autograd import gradcheck

from ttp.geometry import ShapeError
from ttp.losses import (
    chamfer_consistency_loss,
    chamfer_coverage_loss,
    mask_loss,
    silhouette_distance_field,
    soft_iou_loss,
)

# ---------------------------------------------------------------------------------------------
# numpy references


def pixel_centres(height: int, width: int) -> np.ndarray:
    """(H, W, 2) NDC pixel centres (x, y), align_corners=False."""
    xs = (2 * np.arange(width) + 1) / width - 1
    ys = (2 * np.arange(height) + 1) / height - 1
    return np.stack(np.meshgrid(xs, ys, indexing="xy"), -1)


def brute_force_field(mask: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """(H, W) distance to the nearest object pixel in pixels * 2 / W (0 if no object)."""
    height, width = mask.shape
    inside = np.argwhere(mask >= threshold)  # (M, 2) rows, cols
    if len(inside) == 0:
        return np.zeros(mask.shape)
    rows, cols = np.mgrid[:height, :width]
    pix = np.stack((rows.ravel(), cols.ravel()), -1)
    d = np.sqrt(((pix[:, None, :] - inside[None, :, :]) ** 2).sum(-1)).min(1)
    return d.reshape(height, width) * 2.0 / width


def bilinear_numpy(field: np.ndarray, x: float, y: float) -> float:
    """grid_sample(bilinear, border, align_corners=False) of one (H, W) field at NDC (x, y)."""
    height, width = field.shape
    px = np.clip(((x + 1) * width - 1) / 2, 0, width - 1)
    py = np.clip(((y + 1) * height - 1) / 2, 0, height - 1)
    x0, y0 = int(np.floor(px)), int(np.floor(py))
    x1, y1 = min(x0 + 1, width - 1), min(y0 + 1, height - 1)
    fx, fy = px - x0, py - y0
    top = (1 - fx) * field[y0, x0] + fx * field[y0, x1]
    bottom = (1 - fx) * field[y1, x0] + fx * field[y1, x1]
    return (1 - fy) * top + fy * bottom


def consistency_numpy(points: np.ndarray, field: np.ndarray) -> np.ndarray:
    """(B,) the consistency term, one point at a time."""
    out = []
    for u, f in zip(points, field, strict=True):
        height, width = f.shape
        lx, ly = 1 - 1 / width, 1 - 1 / height
        values = []
        for x, y in u:
            cx, cy = np.clip(x, -lx, lx), np.clip(y, -ly, ly)
            excess = np.hypot(x - cx, (y - cy) * height / width)
            values.append(bilinear_numpy(f, cx, cy) + excess)
        out.append(np.mean(values))
    return np.array(out)


def coverage_numpy(points: np.ndarray, mask: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """(B,) mean over mask pixels of the distance to the nearest point, aspect-scaled."""
    out = []
    for u, m in zip(points, mask, strict=True):
        height, width = m.shape
        centres = pixel_centres(height, width)[m >= threshold]  # (M, 2)
        if len(centres) == 0:
            out.append(0.0)
            continue
        scale = np.array([1.0, height / width])
        d = np.sqrt((((centres[:, None] - u[None]) * scale) ** 2).sum(-1)).min(1)
        out.append(d.mean())
    return np.array(out)


def as_np(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().double().numpy()


# ---------------------------------------------------------------------------------------------
# silhouette_distance_field


@pytest.mark.parametrize("size", [(16, 16), (12, 20), (21, 9)])
def test_distance_field_matches_brute_force(size, dtype, device, generator):
    height, width = size
    masks = ellipse_masks(3, height, width, generator=generator, dtype=dtype).to(device)
    field = silhouette_distance_field(masks)
    assert field.shape == masks.shape and field.dtype == dtype and field.device == device
    assert not field.requires_grad
    for b in range(3):
        ref = brute_force_field(as_np(masks[b]))
        # float32 inputs give float32 fields
        np.testing.assert_allclose(as_np(field[b]), ref, rtol=1e-6, atol=1e-7)


def test_distance_field_zero_inside_and_units():
    mask = torch.zeros(1, 10, 20)
    mask[0, :, :5] = 1.0
    field = silhouette_distance_field(mask)
    assert torch.all(field[0, :, :5] == 0)
    # pixel column 9 is 5 pixels from column 4: 5 * 2 / W
    torch.testing.assert_close(field[0, :, 9], torch.full((10,), 0.5))


def test_distance_field_threshold_and_soft_masks():
    mask = torch.tensor([[[0.2, 0.5, 0.7, 0.49]]])
    field = silhouette_distance_field(mask)
    torch.testing.assert_close(field, torch.tensor([[[0.5, 0.0, 0.0, 0.5]]]))
    field = silhouette_distance_field(mask, threshold=0.6)
    torch.testing.assert_close(field, torch.tensor([[[1.0, 0.5, 0.0, 0.5]]]))


def test_distance_field_empty_mask_is_zero():
    masks = torch.zeros(2, 6, 6)
    masks[1, 2, 2] = 1.0
    field = silhouette_distance_field(masks)
    assert torch.all(field[0] == 0)
    assert field[1].max() > 0


def test_distance_field_errors():
    with pytest.raises(ShapeError, match=r"mask: expected shape \(B, H, W\)"):
        silhouette_distance_field(torch.zeros(1, 1, 4, 4))
    with pytest.raises(TypeError, match="mask: expected a floating-point tensor"):
        silhouette_distance_field(torch.zeros(1, 4, 4, dtype=torch.int64))
    with pytest.raises(TypeError, match=r"mask: expected a torch\.Tensor"):
        silhouette_distance_field(np.zeros((1, 4, 4)))


# ---------------------------------------------------------------------------------------------
# chamfer_consistency_loss


@pytest.mark.parametrize("size", [(16, 16), (12, 20)])
def test_consistency_matches_reference(size, dtype, device, generator):
    height, width = size
    masks = ellipse_masks(3, height, width, generator=generator, dtype=dtype).to(device)
    # points inside the image and beyond it (|u| up to 1.5)
    points = random_points2d(3, 25, generator=generator, spread=1.5, dtype=dtype).to(device)
    field = silhouette_distance_field(masks)
    values = chamfer_consistency_loss(points, field, reduction="none")
    assert values.shape == (3,) and values.dtype == dtype and values.device == device
    ref = consistency_numpy(as_np(points), as_np(field))
    np.testing.assert_allclose(as_np(values), ref, rtol=1e-5 if dtype == torch.float32 else 1e-10)


def test_consistency_zero_on_the_object(generator):
    masks = torch.ones(2, 8, 8, dtype=torch.float64)
    points = random_points2d(2, 10, generator=generator, dtype=torch.float64).requires_grad_()
    loss = chamfer_consistency_loss(points, silhouette_distance_field(masks))
    loss.backward()
    assert loss == 0 and torch.all(points.grad == 0)


def test_consistency_pulls_outside_points_in():
    mask = torch.zeros(1, 32, 32, dtype=torch.float64)
    mask[0, 12:20, 12:20] = 1.0  # a square around the centre
    field = silhouette_distance_field(mask)
    points = torch.tensor(
        [[[0.7, 0.0], [-0.6, 0.5], [0.0, -0.8], [1.6, 0.3], [-1.3, -1.4]]], dtype=torch.float64
    ).requires_grad_()
    chamfer_consistency_loss(points, field).backward()
    step = -points.grad[0]  # a descent step
    inward = (step * -points.detach()[0]).sum(-1)
    assert torch.all(inward > 0), step
    # points beyond the image (the last two) are still pulled in
    assert torch.all(step[3:].norm(dim=-1) > 0)


def test_consistency_outside_image_is_an_upper_bound():
    """Beyond the image, field at the nearest in-image point plus the excess distance."""
    mask = torch.zeros(1, 8, 8, dtype=torch.float64)
    mask[0, 3:5, 3:5] = 1.0
    field = silhouette_distance_field(mask)
    point = torch.tensor([[[2.0, 0.0]]], dtype=torch.float64)
    edge = torch.tensor([[[7 / 8, 0.0]]], dtype=torch.float64)
    expected = chamfer_consistency_loss(edge, field) + (2.0 - 7 / 8)
    torch.testing.assert_close(chamfer_consistency_loss(point, field), expected)
    # the true distance from (2, 0) to the square's nearest pixel centre (0.125, 0) is 1.875
    assert chamfer_consistency_loss(point, field) >= 1.875 - 1e-12


def test_consistency_gradcheck(generator):
    masks = ellipse_masks(2, 10, 12, generator=generator)
    field = silhouette_distance_field(masks)
    points = random_points2d(2, 6, generator=generator, spread=1.3).requires_grad_()
    assert gradcheck(lambda p: chamfer_consistency_loss(p, field, reduction="none"), (points,))


def test_consistency_empty_mask_is_zero_with_zero_gradient(generator):
    field = silhouette_distance_field(torch.zeros(2, 8, 8, dtype=torch.float64))
    points = random_points2d(2, 5, generator=generator).requires_grad_()
    loss = chamfer_consistency_loss(points, field)
    loss.backward()
    assert loss == 0 and torch.all(points.grad == 0)


def test_consistency_casts_field_dtype(generator):
    field = silhouette_distance_field(ellipse_masks(1, 8, 8, generator=generator))  # float64
    points = random_points2d(1, 4, generator=generator, dtype=torch.float32)
    assert chamfer_consistency_loss(points, field).dtype == torch.float32


def test_consistency_errors():
    field = torch.zeros(2, 8, 8)
    with pytest.raises(ShapeError, match=r"points: expected shape \(B, N, 2\)"):
        chamfer_consistency_loss(torch.zeros(2, 5, 3), field)
    with pytest.raises(ShapeError, match=r"distance_field: expected shape \(B, H, W\) with B=3"):
        chamfer_consistency_loss(torch.zeros(3, 5, 2), field)
    with pytest.raises(ValueError, match="points: expected at least one point"):
        chamfer_consistency_loss(torch.zeros(2, 0, 2), field)
    with pytest.raises(ValueError, match="reduction: expected one of 'none', 'mean', 'sum'"):
        chamfer_consistency_loss(torch.zeros(2, 5, 2), field, reduction="max")


# ---------------------------------------------------------------------------------------------
# chamfer_coverage_loss


@pytest.mark.parametrize("size", [(16, 16), (12, 20), (20, 12)])
def test_coverage_matches_brute_force(size, dtype, device, generator):
    height, width = size
    masks = ellipse_masks(3, height, width, generator=generator, dtype=dtype).to(device)
    points = random_points2d(3, 17, generator=generator, dtype=dtype).to(device)
    values = chamfer_coverage_loss(points, masks, reduction="none")
    assert values.shape == (3,) and values.dtype == dtype and values.device == device
    ref = coverage_numpy(as_np(points), as_np(masks))
    np.testing.assert_allclose(as_np(values), ref, rtol=1e-5 if dtype == torch.float32 else 1e-12)


@pytest.mark.parametrize("chunk_size", [1, 7, 100, 10_000])
def test_coverage_chunking_does_not_change_the_value(chunk_size, generator):
    masks = ellipse_masks(2, 16, 16, generator=generator)
    points = random_points2d(2, 9, generator=generator)
    full = chamfer_coverage_loss(points, masks, reduction="none")
    chunked = chamfer_coverage_loss(points, masks, chunk_size=chunk_size, reduction="none")
    torch.testing.assert_close(chunked, full, rtol=0, atol=0)


def test_coverage_masks_of_different_sizes_and_empty(generator):
    masks = ellipse_masks(3, 16, 16, generator=generator)
    masks[1] = 0.0
    masks[2] = 0.0
    masks[2, 3, 4] = 1.0  # a single pixel
    points = random_points2d(3, 9, generator=generator).requires_grad_()
    values = chamfer_coverage_loss(points, masks, reduction="none")
    ref = coverage_numpy(as_np(points), as_np(masks))
    np.testing.assert_allclose(as_np(values), ref, rtol=1e-12)
    values[1].backward()
    assert values[1] == 0 and torch.all(points.grad == 0)


def test_coverage_all_masks_empty(generator):
    points = random_points2d(2, 4, generator=generator).requires_grad_()
    loss = chamfer_coverage_loss(points, torch.zeros(2, 8, 8, dtype=torch.float64))
    loss.backward()
    assert loss == 0 and torch.all(points.grad == 0)
    loss = chamfer_coverage_loss(
        points, torch.zeros(2, 8, 8, dtype=torch.float64), num_samples=5, generator=generator
    )
    assert loss == 0


def test_coverage_gradcheck(generator):
    masks = ellipse_masks(2, 10, 14, generator=generator)
    points = random_points2d(2, 5, generator=generator).requires_grad_()
    assert gradcheck(lambda p: chamfer_coverage_loss(p, masks, reduction="none"), (points,))


def test_coverage_gradient_goes_to_the_nearest_points():
    mask = torch.zeros(1, 4, 4, dtype=torch.float64)
    mask[0, 1, 1] = 1.0  # centre (-0.25, -0.25)
    points = torch.tensor([[[-0.25, 0.25], [0.5, 0.5]]], dtype=torch.float64, requires_grad=True)
    chamfer_coverage_loss(points, mask).backward()
    torch.testing.assert_close(points.grad, torch.tensor([[[0.0, 1.0], [0.0, 0.0]]]).double())


def test_coverage_point_on_a_pixel_centre_has_finite_gradient():
    mask = torch.zeros(1, 4, 4, dtype=torch.float64)
    mask[0, 1, 1] = 1.0
    points = torch.tensor([[[-0.25, -0.25]]], dtype=torch.float64, requires_grad=True)
    loss = chamfer_coverage_loss(points, mask)
    loss.backward()
    assert loss == 0 and torch.all(torch.isfinite(points.grad))


def test_coverage_sampling_is_reproducible_and_unbiased(generator):
    masks = ellipse_masks(2, 32, 32, generator=generator)
    points = random_points2d(2, 20, generator=generator)
    full = chamfer_coverage_loss(points, masks, reduction="none")
    one = chamfer_coverage_loss(
        points, masks, num_samples=64, generator=torch.Generator().manual_seed(3), reduction="none"
    )
    two = chamfer_coverage_loss(
        points, masks, num_samples=64, generator=torch.Generator().manual_seed(3), reduction="none"
    )
    torch.testing.assert_close(one, two, rtol=0, atol=0)
    many = chamfer_coverage_loss(points, masks, num_samples=20_000, generator=generator)
    # the per-pixel distances have a std below 0.3, so the standard error is below 0.003
    assert abs(float(many) - float(full.mean())) < 0.01


def test_coverage_sampled_pixels_lie_in_the_mask(generator):
    """With a one-pixel mask every sample is that pixel, so the estimate is exact."""
    mask = torch.zeros(1, 8, 8, dtype=torch.float64)
    mask[0, 5, 2] = 1.0
    points = random_points2d(1, 3, generator=generator)
    full = chamfer_coverage_loss(points, mask)
    sampled = chamfer_coverage_loss(points, mask, num_samples=10, generator=generator)
    torch.testing.assert_close(sampled, full)


def test_coverage_errors():
    points, mask = torch.zeros(2, 5, 2), torch.zeros(2, 8, 8)
    with pytest.raises(ShapeError, match=r"mask: expected shape \(B, H, W\) with B=2"):
        chamfer_coverage_loss(points, torch.zeros(3, 8, 8))
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="num_samples: expected a positive int"):
            chamfer_coverage_loss(points, mask, num_samples=bad)
        with pytest.raises(ValueError, match="chunk_size: expected a positive int"):
            chamfer_coverage_loss(points, mask, chunk_size=bad)
    with pytest.raises(TypeError, match="mask: expected a floating-point tensor"):
        chamfer_coverage_loss(points, mask.long())


# ---------------------------------------------------------------------------------------------
# mask_loss, soft_iou_loss


def test_mask_and_iou_match_numpy(dtype, device, generator):
    masks = ellipse_masks(3, 12, 10, generator=generator, dtype=dtype).to(device)
    silhouette = torch.rand(3, 12, 10, generator=generator, dtype=torch.float64)
    silhouette = silhouette.to(device=device, dtype=dtype)
    s, m = as_np(silhouette), as_np(masks)
    l1 = mask_loss(silhouette, masks, reduction="none")
    iou = soft_iou_loss(silhouette, masks, reduction="none")
    assert l1.dtype == iou.dtype == dtype and l1.shape == iou.shape == (3,)
    rtol = 1e-5 if dtype == torch.float32 else 1e-12
    np.testing.assert_allclose(as_np(l1), np.abs(s - m).mean((1, 2)), rtol=rtol)
    ref = 1 - (s * m).sum((1, 2)) / (s + m - s * m).sum((1, 2))
    np.testing.assert_allclose(as_np(iou), ref, rtol=rtol)


def test_soft_iou_perfect_and_disjoint():
    m = torch.tensor([[[1.0, 0.0, 1.0]]])
    assert soft_iou_loss(m, m) == 0
    assert soft_iou_loss(1 - m, m) == 1


def test_mask_and_iou_gradcheck(generator):
    masks = ellipse_masks(2, 6, 5, generator=generator)
    s = torch.rand(2, 6, 5, generator=generator, dtype=torch.float64).requires_grad_()
    assert gradcheck(lambda x: soft_iou_loss(x, masks, reduction="none"), (s,))
    # L1 is not differentiable where s == m; the random s avoids it
    assert gradcheck(lambda x: mask_loss(x, masks, reduction="none"), (s,))


def test_soft_iou_empty_is_zero_with_zero_gradient():
    s = torch.zeros(2, 4, 4, dtype=torch.float64, requires_grad=True)
    loss = soft_iou_loss(s, torch.zeros(2, 4, 4, dtype=torch.float64))
    loss.backward()
    assert loss == 0 and torch.all(s.grad == 0)
    s = torch.full((1, 4, 4), 0.5, dtype=torch.float64, requires_grad=True)
    loss = soft_iou_loss(s, torch.zeros(1, 4, 4, dtype=torch.float64))
    loss.backward()
    assert loss == 1 and torch.all(torch.isfinite(s.grad))


def test_mask_losses_errors():
    s = torch.zeros(2, 4, 4)
    with pytest.raises(ShapeError, match=r"mask: expected shape \(B, H, W\) with B=2, H=4, W=4"):
        mask_loss(s, torch.zeros(2, 4, 5))
    with pytest.raises(ShapeError, match=r"silhouette: expected shape \(B, H, W\)"):
        soft_iou_loss(torch.zeros(2, 1, 4, 4), s)
    with pytest.raises(TypeError, match=r"silhouette: expected a torch\.Tensor"):
        mask_loss([[0.0]], s)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_points_are_an_error(bad):
    """A NaN point used to give a finite coverage loss and to crash grid_sample's backward in
    the consistency loss; both now name the argument."""
    mask = torch.zeros(1, 8, 8)
    mask[0, 2:6, 2:6] = 1.0
    points = torch.zeros(1, 3, 2)
    points[0, 1, 0] = bad
    with pytest.raises(ValueError, match="points: expected finite values"):
        chamfer_coverage_loss(points, mask)
    with pytest.raises(ValueError, match="points: expected finite values"):
        chamfer_consistency_loss(points, silhouette_distance_field(mask))
