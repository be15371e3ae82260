"""Solver failure is data: NaN, Inf and inputs too large for the normal equations end in
``converged=False`` for those samples (with finite outputs and zero gradients), never in a raw
``torch.linalg`` error, and leave the other samples' solutions unchanged. float16/bfloat16
are refused at the entry, naming the argument."""

from __future__ import annotations

import pytest
import torch
from solver_builders import small_deform_problem

from ttp.solvers import PoseDeformSolver, PoseSolver

F64 = torch.float64


def _problem(dtype=torch.float32):
    return small_deform_problem(4, 16, 2, generator=torch.Generator().manual_seed(1), dtype=dtype)


def _spoil(x: torch.Tensor, how: str) -> torch.Tensor:
    x = x.clone()
    if how == "nan":
        x[1, 0, 0] = float("nan")
    elif how == "inf":
        x[1, 3, 1] = float("-inf")
    else:  # beyond finfo.max ** 0.25: squares in the normal equations would overflow
        x[1] *= 1e30 if x.dtype == torch.float32 else 1e200
    return x


@pytest.mark.parametrize("how", ["nan", "inf", "huge"])
@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["f32", "f64"])
@pytest.mark.parametrize("method", ["joint", "alternate"])
def test_bad_sample_is_not_converged_and_spares_the_others(how, dtype, method):
    p = _problem(dtype)
    points = _spoil(p.points2d, how).requires_grad_()
    rounds = {"n_iters": 2} if method == "alternate" else {}
    solver = PoseDeformSolver(gamma=0.05, method=method, check_values=False, **rounds)
    out = solver(points, p.template, p.basis, p.visibility)
    assert out.converged.tolist() == [True, False, True, True]
    for name in ("rotation", "translation", "scale", "coefficients", "vertices", "cost"):
        assert torch.isfinite(getattr(out, name)).all(), name
    clean = solver(p.points2d, p.template, p.basis, p.visibility)
    keep = [0, 2, 3]
    torch.testing.assert_close(out.rotation[keep], clean.rotation[keep], rtol=0, atol=0)
    out.vertices.sum().backward()
    assert torch.isfinite(points.grad).all() and (points.grad[1] == 0).all()


def test_bad_shared_template_fails_every_sample():
    p = _problem()
    template = p.template.clone()
    template[0, 0] = float("nan")
    out = PoseSolver(check_values=False)(p.points2d, template)
    assert not out.converged.any() and torch.isfinite(out.rotation).all()


def test_huge_inputs_with_checks_on_are_data_too():
    """check_values=True refuses NaN and Inf with a ValueError; finite but huge inputs are a
    failed solve, reported in ``converged``."""
    p = _problem()
    with pytest.raises(ValueError, match="points2d: expected finite values"):
        PoseDeformSolver()(_spoil(p.points2d, "nan"), p.template, p.basis)
    out = PoseDeformSolver()(_spoil(p.points2d, "huge"), p.template, p.basis)
    assert out.converged.tolist() == [True, False, True, True]


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_is_refused(dtype):
    p = _problem()
    with pytest.raises(TypeError, match=r"points2d: expected float32 or float64"):
        PoseDeformSolver()(p.points2d.to(dtype), p.template.to(dtype), p.basis.to(dtype))


def test_negative_visibility_unchecked_is_not_converged():
    """Negative weights made the normal equations indefinite: a raw SVD error before."""
    p = _problem()
    visibility = p.visibility.clone()
    visibility[2, :3] = -0.5
    out = PoseDeformSolver(check_values=False)(p.points2d, p.template, p.basis, visibility)
    assert out.converged.tolist() == [True, True, False, True]
    assert torch.isfinite(out.rotation).all()


def test_a_solution_no_better_than_the_trivial_one_is_not_converged():
    """explains_data: the scale -> 0 limit costs the points' spread; a solve that does not
    beat it (a scale at its floor, a stationary point above it) is degenerate."""
    from ttp.solvers._inputs import Correspondences
    from ttp.solvers._solve import explains_data

    g = torch.Generator().manual_seed(0)
    points = torch.randn(3, 10, 2, generator=g, dtype=torch.float64)
    visibility = torch.ones(3, 10, dtype=torch.float64)
    data = Correspondences(
        points, visibility, torch.randn(10, 3, dtype=torch.float64),
        torch.zeros(0, 10, 3, dtype=torch.float64), torch.zeros((), dtype=torch.float64),
    )  # fmt: skip
    spread = ((points - points.mean(1, keepdim=True)) ** 2).sum((1, 2))
    cost = torch.stack((0.5 * spread[0], spread[1], 2 * spread[2]))
    assert explains_data(data, cost).tolist() == [True, False, False]
    # a solve of the same random points converges where it explains some of their spread
    out = PoseSolver()(points, data.template, visibility)
    assert (out.converged == (out.cost < spread * (1 - 1e-8))).all()
