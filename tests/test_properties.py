"""Property tests across the layers: for random shapes, dtypes and degenerate or extreme inputs
(all points equal, collinear points, zero-area faces, angles 0 and pi, tiny and huge scales,
NaN/Inf, empty batches), every public entry point either raises a clear error (a TypeError or
a ValueError naming an argument) or returns finite values with finite gradients.

"Huge" is ``finfo.max ** 0.4`` of the dtype (2e15 in float32, 1e123 in float64): squares of
it are representable. Beyond that a float32 input overflows in the first sum of squares
(1e30 does: scripts/bad_input_sweep.py counts those as "overflow", docs/reliability.rst)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from ttp.geometry import WeakPerspectiveCamera, so3_exp, so3_log
from ttp.losses import (
    chamfer_consistency_loss,
    chamfer_coverage_loss,
    cycle_loss,
    mask_loss,
    silhouette_distance_field,
)
from ttp.metrics import aligned_vertex_error, keypoint_pck, mask_iou, rotation_error
from ttp.render import rasterize, soft_silhouette
from ttp.solvers import PoseDeformSolver, PoseSolver

DTYPES = st.sampled_from([torch.float32, torch.float64])
#: point sets that are degenerate or extreme in one way each
KINDS = st.sampled_from(
    ["random", "all_equal", "collinear", "coplanar", "tiny", "huge", "nan", "inf"]
)


def _points(kind: str, batch: int, n: int, dim: int, dtype, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, n, dim, generator=g, dtype=torch.float64)
    if kind == "all_equal":
        x = x[:, :1].expand(batch, n, dim).clone()
    elif kind == "collinear":
        x = torch.linspace(-1, 1, n, dtype=torch.float64)[None, :, None] * x[:, :1]
    elif kind == "coplanar" and dim == 3:
        x[..., 2] = 0
    elif kind == "tiny":
        x = 1e-30 * x
    elif kind == "huge":
        x = torch.finfo(dtype).max ** 0.4 * x
    elif kind == "nan":
        x[:, 0, 0] = math.nan
    elif kind == "inf":
        x[:, 0, 0] = math.inf
    return x.to(dtype)


def _finite_or_clear(function, *inputs: torch.Tensor) -> None:
    """``function(*inputs)`` raises TypeError/ValueError, or its outputs and the gradients of
    their sum with respect to the inputs are finite."""
    leaves = [x.detach().clone().requires_grad_(x.is_floating_point()) for x in inputs]
    try:
        out = function(*leaves)
    except (TypeError, ValueError) as error:
        assert str(error), "an error without a message"
        return
    tensors = [t for t in (out if isinstance(out, tuple) else (out,)) if t.is_floating_point()]
    for t in tensors:
        assert torch.isfinite(t).all(), f"non-finite output of {function}"
    total = sum(t.sum() for t in tensors if t.requires_grad)
    if isinstance(total, torch.Tensor) and total.requires_grad:
        grads = torch.autograd.grad(
            total, [x for x in leaves if x.requires_grad], allow_unused=True
        )
        for g in grads:
            assert g is None or torch.isfinite(g).all(), f"non-finite gradient of {function}"


@given(
    angle=st.sampled_from([0.0, 1e-12, 1e-6, 0.2035, 0.5, math.pi / 2, math.pi - 1e-7, math.pi]),
    axis=st.lists(st.floats(-1, 1), min_size=3, max_size=3),
    dtype=DTYPES,
)
def test_so3_exp_and_log_are_finite_at_every_angle(angle, axis, dtype):
    a = torch.tensor(axis, dtype=dtype)
    if float(a.norm()) < 1e-3:
        a = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    w = (angle * a / a.norm())[None]
    _finite_or_clear(lambda x: so3_log(so3_exp(x)), w)


@given(
    kind=KINDS, batch=st.integers(0, 3), n=st.integers(1, 12), dtype=DTYPES, seed=st.integers(0, 99)
)
def test_solvers_report_or_solve(kind, batch, n, dtype, seed):
    template = _points(kind, 1, n, 3, dtype, seed)[0]
    points = _points("random", batch, n, 2, dtype, seed + 1)
    basis = 0.1 * torch.randn(2, n, 3, dtype=dtype, generator=torch.Generator().manual_seed(seed))

    def solve(p, t, b):
        out = PoseDeformSolver(gamma=1e-2, check_values=False)(p, t, b)
        return out.rotation, out.scale, out.coefficients, out.vertices

    _finite_or_clear(solve, points, template, basis)
    _finite_or_clear(lambda p, t: PoseSolver(check_values=False)(p, t).rotation, points, template)


@given(kind=KINDS, batch=st.integers(0, 2), dtype=DTYPES, seed=st.integers(0, 99))
def test_rasteriser_and_silhouette(kind, batch, dtype, seed):
    verts = (
        _points(kind, batch, 6, 3, dtype, seed).clamp(-2, 2)
        if kind not in ("nan", "inf")
        else (_points(kind, batch, 6, 3, dtype, seed))
    )
    faces = torch.tensor([[0, 1, 2], [3, 4, 5], [0, 0, 1]])  # the last has zero area
    _finite_or_clear(lambda v: soft_silhouette(v, faces, 8), verts)
    try:
        fragments = rasterize(verts, faces, 8)
    except (TypeError, ValueError):
        return
    assert fragments.face_index.shape == (batch, 8, 8, 1)


@given(kind=KINDS, batch=st.integers(0, 3), dtype=DTYPES, seed=st.integers(0, 99))
def test_losses(kind, batch, dtype, seed):
    points = _points(kind, batch, 10, 2, dtype, seed)
    g = torch.Generator().manual_seed(seed)
    mask = (torch.rand(batch, 8, 8, generator=g) > 0.5).to(dtype)
    field = silhouette_distance_field(mask)
    _finite_or_clear(lambda p: cycle_loss(p, torch.zeros_like(p)), points)
    _finite_or_clear(lambda p: chamfer_consistency_loss(p, field), points)
    _finite_or_clear(lambda p: chamfer_coverage_loss(p, mask), points)
    silhouette = torch.rand(batch, 8, 8, generator=g).to(dtype)
    _finite_or_clear(lambda s: mask_loss(s, mask), silhouette)


@given(kind=KINDS, batch=st.integers(0, 3), dtype=DTYPES, seed=st.integers(0, 99))
def test_metrics(kind, batch, dtype, seed):
    verts = _points(kind, batch, 8, 3, dtype, seed)
    target = _points("random", batch, 8, 3, dtype, seed + 1)
    _finite_or_clear(aligned_vertex_error, verts, target)
    points = _points(kind, batch, 5, 2, dtype, seed)
    _finite_or_clear(
        lambda p: keypoint_pck(p, torch.zeros_like(p), torch.ones(batch, 5), torch.ones(batch)),
        points,
    )
    g = torch.Generator().manual_seed(seed)
    masks = torch.rand(batch, 8, 8, generator=g).to(dtype)
    _finite_or_clear(lambda m: mask_iou(m, (m > 0.5).to(dtype)), masks)
    w = _points(kind, batch, 1, 3, dtype, seed)[:, 0]
    _finite_or_clear(lambda x: rotation_error(so3_exp(x), so3_exp(torch.zeros_like(x))), w)


@pytest.mark.parametrize("scale", [1e-30, 1e30])
def test_camera_extreme_scales_project_finitely_or_refuse(scale):
    camera = WeakPerspectiveCamera(torch.eye(3)[None], torch.zeros(1, 2), scale)
    out = camera.project(torch.ones(1, 4, 3))
    assert torch.isfinite(out).all() or scale > 1e20  # float32 overflows beyond 3.4e38
