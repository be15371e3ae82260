"""The rule for secondary inputs, everywhere: the main input sets the dtype, a bool mask or
visibility is 0/1 weights, another float dtype is cast; each function gives the same result
as on inputs cast by hand (``ttp.geometry.as_dtype_of``)."""

from __future__ import annotations

import pytest
import torch

from ttp.geometry import as_dtype_of
from ttp.losses import (
    chamfer_coverage_loss,
    cycle_loss,
    deformation_loss,
    keypoint_reprojection_loss,
    mask_loss,
    silhouette_distance_field,
    soft_iou_loss,
    visibility_loss,
)
from ttp.metrics import keypoint_pck, mask_iou

g = torch.Generator().manual_seed(0)
B, H, W, N, P = 2, 12, 12, 9, 4
SIL = torch.rand(B, H, W, generator=g)
MASK = torch.rand(B, H, W, generator=g) > 0.5
POINTS = torch.rand(B, N, 2, generator=g) * 2 - 1
VIS = torch.rand(B, N, generator=g) > 0.3
KP = torch.rand(B, P, 2, generator=g) * 2 - 1
MATRIX = torch.eye(N)[:P]

# (name, function of the secondary inputs, the secondary inputs as users have them)
CASES = [
    ("mask_iou", lambda m: mask_iou(SIL, m), (MASK,)),
    ("mask_loss", lambda m: mask_loss(SIL, m), (MASK,)),
    ("soft_iou_loss", lambda m: soft_iou_loss(SIL, m), (MASK,)),
    ("chamfer_coverage_loss", lambda m: chamfer_coverage_loss(POINTS, m), (MASK,)),
    ("cycle_loss", lambda p, v: cycle_loss(POINTS, p, v), (POINTS.double(), VIS)),
    ("visibility_loss", lambda t: visibility_loss(VIS.float().clamp(0.1, 0.9), t), (VIS,)),
    (
        "keypoint_reprojection_loss",
        lambda k, m, v: keypoint_reprojection_loss(POINTS, k, m, v),
        (KP.double(), MATRIX.double(), VIS[:, :P]),
    ),
    (
        "deformation_loss",
        lambda t: deformation_loss(POINTS.new_zeros(B, N, 3) + 0.1, t),
        (torch.zeros(N, 3, dtype=torch.float64),),
    ),
    (
        "keypoint_pck",
        lambda t, v: keypoint_pck(POINTS, t, v, torch.ones(B)),
        (POINTS.double() + 0.05, VIS),
    ),
]


@pytest.mark.parametrize(("name", "function", "inputs"), CASES, ids=[c[0] for c in CASES])
def test_bool_and_other_floats_equal_the_cast_inputs(name, function, inputs):
    cast = [as_dtype_of(x, POINTS) for x in inputs]
    assert all(x.dtype == torch.float32 for x in cast)
    torch.testing.assert_close(function(*inputs), function(*cast), rtol=0, atol=0)


def test_bool_mask_distance_field():
    field = silhouette_distance_field(MASK)
    assert field.dtype == torch.get_default_dtype()
    torch.testing.assert_close(field, silhouette_distance_field(MASK.float()), rtol=0, atol=0)


def test_integer_inputs_stay_errors():
    """An integer mask is more often 0-255 than 0/1: it is refused, not cast."""
    with pytest.raises(TypeError, match="mask: expected a floating-point tensor"):
        mask_iou(SIL, MASK.long())
    assert as_dtype_of(MASK.long(), SIL).dtype == torch.int64
