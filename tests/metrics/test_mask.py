"""Tests for ``ttp.metrics.mask_iou``: the soft silhouette IoU of CMR and TTP.

References: a numpy transcription of CMR's ``benchmark/evaluate.py`` IoU (``intersection =
gt * pred``, ``union = gt + pred - intersection``, per image), a per-image loop, and
hand-counted pixels.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ttp.geometry import ShapeError
from ttp.metrics import mask_iou

F64 = torch.float64


def soft_pair(batch=3, size=8, *, dtype=F64, seed=0):
    g = torch.Generator().manual_seed(seed)
    silhouette = torch.rand(batch, size, size, generator=g, dtype=F64)
    mask = (torch.rand(batch, size, size, generator=g, dtype=F64) > 0.5).to(F64)
    return silhouette.to(dtype), mask.to(dtype)


def cmr_iou(silhouette: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    """CMR's evaluate(): per-image soft IoU on flattened numpy arrays."""
    bs = mask.shape[0]
    gt = mask.reshape(bs, -1).double().numpy()
    pred = silhouette.reshape(bs, -1).double().numpy()
    intersection = gt * pred
    union = gt + pred - intersection
    return intersection.sum(1) / union.sum(1)


# ----------------------------------------------------------------------------------------------
# values
# ----------------------------------------------------------------------------------------------


def test_matches_cmr_evaluation(dtype, tol):
    silhouette, mask = soft_pair(dtype=dtype)
    iou = mask_iou(silhouette, mask, reduction="none")
    np.testing.assert_allclose(iou.double().numpy(), cmr_iou(silhouette, mask), **tol)
    torch.testing.assert_close(mask_iou(silhouette, mask), iou.mean(), **tol)


def test_hand_counted_binary_masks():
    mask = torch.zeros(1, 4, 4)
    mask[0, :2, :2] = 1.0  # 4 pixels
    silhouette = torch.zeros(1, 4, 4)
    silhouette[0, :2, 1:3] = 1.0  # 4 pixels, 2 shared
    assert mask_iou(silhouette, mask).item() == pytest.approx(2 / 6)
    assert mask_iou(mask, mask).item() == 1.0
    assert mask_iou(1.0 - mask, mask).item() == 0.0


def test_soft_silhouette_is_not_thresholded():
    mask = torch.ones(1, 3, 3)
    assert mask_iou(torch.full((1, 3, 3), 0.25), mask).item() == pytest.approx(0.25)
    assert mask_iou(torch.full((1, 3, 3), 0.75), torch.zeros(1, 3, 3)).item() == 0.0


def test_symmetric(dtype, tol):
    silhouette, mask = soft_pair(dtype=dtype, seed=1)
    torch.testing.assert_close(
        mask_iou(silhouette, mask, "none"), mask_iou(mask, silhouette, "none"), **tol
    )


def test_batched_equals_looped(dtype, tol):
    silhouette, mask = soft_pair(batch=5, dtype=dtype, seed=2)
    batched = mask_iou(silhouette, mask, reduction="none")
    looped = torch.stack([mask_iou(silhouette[b : b + 1], mask[b : b + 1]) for b in range(5)])
    torch.testing.assert_close(batched, looped, **tol)


# ----------------------------------------------------------------------------------------------
# empty images
# ----------------------------------------------------------------------------------------------


def test_both_empty_is_one_with_zero_gradient(dtype):
    silhouette = torch.zeros(2, 4, 4, dtype=dtype, requires_grad=True)
    mask = torch.zeros(2, 4, 4, dtype=dtype)
    mask[1, 0, 0] = 1.0
    iou = mask_iou(silhouette, mask, reduction="none")
    assert iou.tolist() == [1.0, 0.0]
    (grad,) = torch.autograd.grad(iou[0], silhouette)
    assert torch.isfinite(grad).all() and (grad == 0).all()


def test_tiny_union_is_divided_not_clamped():
    """A silhouette of 1e-300 on an empty mask is IoU 0, on a one-pixel mask IoU 1e-300."""
    silhouette = torch.zeros(1, 2, 2, dtype=F64)
    silhouette[0, 0, 0] = 1e-300
    assert mask_iou(silhouette, torch.zeros_like(silhouette)).item() == 0.0
    pixel = torch.zeros_like(silhouette)
    pixel[0, 0, 0] = 1.0
    assert mask_iou(silhouette, pixel).item() == pytest.approx(1e-300, rel=1e-12)


def test_gradients_finite_and_checked():
    silhouette, mask = soft_pair(batch=2, size=4, seed=3)
    silhouette.requires_grad_()
    assert torch.autograd.gradcheck(lambda s: mask_iou(s, mask, "none"), (silhouette,))


# ----------------------------------------------------------------------------------------------
# shapes, dtypes, errors
# ----------------------------------------------------------------------------------------------


def test_shapes_dtype_device(dtype, device):
    silhouette, mask = soft_pair(dtype=dtype)
    silhouette, mask = silhouette.to(device), mask.to(device)
    none = mask_iou(silhouette, mask, reduction="none")
    mean = mask_iou(silhouette, mask)
    assert none.shape == (3,) and mean.shape == ()
    assert none.dtype == dtype and mean.device == silhouette.device


def test_errors():
    x = torch.zeros(2, 4, 4)
    with pytest.raises(ShapeError, match=r"silhouette: expected shape \(B, H, W\), got \(4, 4\)"):
        mask_iou(torch.zeros(4, 4), x)
    with pytest.raises(ShapeError, match=r"mask: expected shape \(B, H, W\) with B=2, H=4, W=4"):
        mask_iou(x, torch.zeros(2, 4, 5))
    with pytest.raises(TypeError, match=r"mask: expected a floating-point tensor"):
        mask_iou(x, x.long())
    with pytest.raises(ValueError, match="reduction: expected one of 'mean', 'none', got 'sum'"):
        mask_iou(x, x, reduction="sum")


@pytest.mark.parametrize(
    ("silhouette_scale", "mask_scale", "name", "message"),
    [
        (1.0, 255.0, "mask", "in \\[0.0, 1.0\\]"),
        (-1.0, 1.0, "silhouette", "in \\[0.0, 1.0\\]"),
        (float("nan"), 1.0, "silhouette", "finite"),
        (1.0, float("inf"), "mask", "finite"),
    ],
)
def test_values_outside_the_unit_interval_are_errors(silhouette_scale, mask_scale, name, message):
    mask = torch.zeros(2, 4, 4)
    mask[:, :2] = 1.0
    with pytest.raises(ValueError, match=f"{name}: expected .*{message}"):
        mask_iou(silhouette_scale * mask, mask_scale * mask)
