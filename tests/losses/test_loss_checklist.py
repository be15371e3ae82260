"""The checklist every loss goes through (kornia style): the three reductions agree, an unknown
reduction is refused with the valid choices, a batch equals its samples one at a time, dtype and
device follow the inputs, an empty batch works, and non-tensors are refused.

Each case builds float64 inputs for a batch of B samples; ``fn(*inputs, reduction=...)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import pytest
import torch
from loss_builders import (
    ellipse_masks,
    icosphere_mesh,
    random_points2d,
    smooth_deformation,
    tiny_feature_network,
)

import ttp.losses
from ttp.geometry import keypoint_matrix, random_rotation
from ttp.losses import (
    ARAPLoss,
    camera_flip_loss,
    chamfer_consistency_loss,
    chamfer_coverage_loss,
    cycle_loss,
    deformation_loss,
    equivariance_loss,
    keypoint_reprojection_loss,
    mask_loss,
    perceptual_loss,
    silhouette_distance_field,
    soft_iou_loss,
    texture_l1_loss,
    texture_ssim_loss,
    visibility_loss,
)


class Case(NamedTuple):
    fn: Callable[..., torch.Tensor]
    build: Callable[[int, torch.Generator], tuple]
    #: indices of the inputs that carry the batch dimension (the others are shared)
    batched: tuple[int, ...]


def _points(b, g):
    return random_points2d(b, 7, generator=g)


def _masks(b, g):
    return ellipse_masks(b, 10, 12, generator=g)


def _images(b, g):
    return torch.rand(b, 3, 12, 12, generator=g, dtype=torch.float64)


_MESH = icosphere_mesh(1)
_ARAP = ARAPLoss(*_MESH)
_NETS = {
    dtype: tiny_feature_network(generator=torch.Generator().manual_seed(0), dtype=dtype)
    for dtype in (torch.float32, torch.float64)
}
_K = keypoint_matrix([0, [1, 2], 6], 7, dtype=torch.float64)


def _affine(b, g):
    A = torch.eye(3, dtype=torch.float64).repeat(b, 1, 1)
    A[:, :2] += 0.2 * torch.randn(b, 2, 3, generator=g, dtype=torch.float64)
    return A


CASES = {
    "chamfer_consistency": Case(
        chamfer_consistency_loss,
        lambda b, g: (_points(b, g), silhouette_distance_field(_masks(b, g))),
        (0, 1),
    ),
    "chamfer_coverage": Case(
        chamfer_coverage_loss, lambda b, g: (_points(b, g), _masks(b, g)), (0, 1)
    ),
    "mask": Case(
        mask_loss,
        lambda b, g: (torch.rand(b, 10, 12, generator=g, dtype=torch.float64), _masks(b, g)),
        (0, 1),
    ),
    "soft_iou": Case(
        soft_iou_loss,
        lambda b, g: (torch.rand(b, 10, 12, generator=g, dtype=torch.float64), _masks(b, g)),
        (0, 1),
    ),
    "cycle": Case(
        cycle_loss,
        lambda b, g: (_points(b, g), _points(b, g), torch.rand(b, 7, generator=g).double()),
        (0, 1, 2),
    ),
    "visibility": Case(
        visibility_loss,
        lambda b, g: (
            torch.rand(b, 7, generator=g, dtype=torch.float64),
            torch.rand(b, 7, generator=g, dtype=torch.float64).round(),
        ),
        (0, 1),
    ),
    "keypoint_reprojection": Case(
        keypoint_reprojection_loss,
        lambda b, g: (
            _points(b, g),
            random_points2d(b, 3, generator=g),
            _K,
            torch.rand(b, 3, generator=g).double().round(),
        ),
        (0, 1, 3),
    ),
    "equivariance": Case(
        equivariance_loss,
        lambda b, g: (_points(b, g), _points(b, g), _affine(b, g)),
        (0, 1, 2),
    ),
    "camera_flip": Case(
        camera_flip_loss,
        lambda b, g: (
            random_rotation(b, generator=g, dtype=torch.float64),
            random_rotation(b, generator=g, dtype=torch.float64),
        ),
        (0, 1),
    ),
    "deformation": Case(
        deformation_loss,
        lambda b, g: (smooth_deformation(_MESH[0], b, generator=g, rigid=False), _MESH[0]),
        (0,),
    ),
    "arap": Case(
        lambda v, reduction="mean": _ARAP(v, reduction=reduction),
        lambda b, g: (smooth_deformation(_MESH[0], b, generator=g),),
        (0,),
    ),
    "texture_l1": Case(
        texture_l1_loss,
        lambda b, g: (_images(b, g), _images(b, g), ellipse_masks(b, 12, 12, generator=g)),
        (0, 1, 2),
    ),
    "texture_ssim": Case(
        texture_ssim_loss,
        lambda b, g: (_images(b, g), _images(b, g), ellipse_masks(b, 12, 12, generator=g)),
        (0, 1, 2),
    ),
    "perceptual": Case(
        lambda r, x, reduction="mean": perceptual_loss(
            r, x, _NETS[getattr(r, "dtype", torch.float64)], reduction=reduction
        ),
        lambda b, g: (_images(b, g), _images(b, g)),
        (0, 1),
    ),
}


@pytest.fixture(params=sorted(CASES))
def case(request: pytest.FixtureRequest) -> Case:
    return CASES[request.param]


def test_reductions_agree(case, generator):
    inputs = case.build(4, generator)
    values = case.fn(*inputs, reduction="none")
    assert values.shape == (4,)
    assert torch.all(torch.isfinite(values))
    torch.testing.assert_close(case.fn(*inputs, reduction="mean"), values.mean())
    torch.testing.assert_close(case.fn(*inputs, reduction="sum"), values.sum())
    torch.testing.assert_close(case.fn(*inputs), values.mean())  # the default is "mean"


def test_empty_batch(case, generator):
    inputs = case.build(0, generator)
    assert case.fn(*inputs, reduction="none").shape == (0,)
    assert case.fn(*inputs) == 0 and case.fn(*inputs, reduction="sum") == 0


def test_unknown_reduction_lists_the_choices(case, generator):
    inputs = case.build(2, generator)
    with pytest.raises(ValueError, match="reduction: expected one of 'none', 'mean', 'sum'"):
        case.fn(*inputs, reduction="batchmean")


def test_batch_equals_samples_one_at_a_time(case, generator):
    inputs = case.build(3, generator)
    values = case.fn(*inputs, reduction="none")
    for b in range(3):
        single = [x[b : b + 1] if i in case.batched else x for i, x in enumerate(inputs)]
        torch.testing.assert_close(case.fn(*single, reduction="none"), values[b : b + 1])


def test_dtype_and_device_follow_the_inputs(case, generator, device):
    inputs = case.build(2, generator)
    for dtype in (torch.float32, torch.float64):
        cast = [x.to(device=device, dtype=dtype) for x in inputs]
        out = case.fn(*cast, reduction="none")
        assert out.dtype == dtype and out.device == device


def test_gradients_are_finite(case, generator):
    inputs = [x.clone().requires_grad_() for x in case.build(2, generator)]
    case.fn(*inputs).backward()
    for x in inputs:
        if x.grad is not None:
            assert torch.all(torch.isfinite(x.grad))


def test_non_tensor_first_argument_is_refused(case, generator):
    inputs = list(case.build(2, generator))
    inputs[0] = inputs[0].tolist()
    with pytest.raises(TypeError, match=r"expected a torch\.Tensor"):
        case.fn(*inputs)


def test_every_public_name_has_an_example():
    for name in ttp.losses.__all__:
        obj = getattr(ttp.losses, name)
        assert obj.__doc__, name
        if name != "AffineWarp":  # a plain result type
            assert "Example:" in obj.__doc__, name
