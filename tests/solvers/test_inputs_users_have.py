"""Inputs users have: bool visibilities (the library's own datasets yield them), a float64
template (trimesh's) beside float32 points, a float32 tensor gamma. ``points2d`` sets the
dtype; the other floating inputs are cast to it, differentiably; integer inputs stay errors."""

from __future__ import annotations

import pytest
import torch
from solver_builders import small_deform_problem

from ttp.solvers import PoseDeformSolver, PoseSolver

F64 = torch.float64
FIELDS = ("rotation", "translation", "scale", "coefficients", "vertices", "cost")


def _problem(dtype=F64):
    return small_deform_problem(3, 16, 2, generator=torch.Generator().manual_seed(3), dtype=dtype)


@pytest.mark.parametrize("solver", [PoseDeformSolver(gamma=0.05), PoseSolver()], ids=type)
def test_bool_visibility_is_zero_one_weights(solver):
    p = _problem()
    mask = torch.ones(3, 16, dtype=torch.bool)
    mask[:, :4] = False
    args = (
        (p.points2d, p.template, p.basis)
        if isinstance(solver, PoseDeformSolver)
        else (
            p.points2d,
            p.template,
        )
    )
    a, b = solver(*args, mask), solver(*args, mask.to(F64))
    for name in ("rotation", "translation", "scale", "cost"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=0)


def test_other_float_dtypes_are_cast_to_points2d():
    """float64 template, basis, visibility and gamma beside float32 points: the float32 solve
    of the cast inputs, and gradients reach the float64 leaves in their own dtype."""
    p = _problem()
    u = p.points2d.float()
    leaves = [x.clone().requires_grad_() for x in (p.template, p.basis, p.visibility)]
    gamma = torch.tensor(0.05, dtype=F64, requires_grad=True)
    mixed = PoseDeformSolver(gamma=gamma)(u, *leaves)
    same = PoseDeformSolver(gamma=gamma.detach().float())(u, *(x.detach().float() for x in leaves))
    for name in FIELDS:
        assert getattr(mixed, name).dtype == torch.float32, name
        torch.testing.assert_close(getattr(mixed, name), getattr(same, name), rtol=0, atol=0)
    mixed.vertices.sum().backward()
    for leaf in (*leaves, gamma):
        assert leaf.grad is not None and leaf.grad.dtype == F64
        assert torch.isfinite(leaf.grad).all()
