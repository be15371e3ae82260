"""Tests for ``ttp.solvers.implicit``: the implicit-function backward of the solves.

References: autograd through a plain differentiable Newton iteration written in the tests
(``solver_references.unrolled_newton``: autograd Hessian, ``matrix_exp`` retraction), run from
a perturbed converged solution until it is back at the solution; the Hessian of the objective by
autograd; finite differences on the manifold.
"""

from __future__ import annotations

import pytest
import torch
from solver_builders import small_deform_problem
from solver_references import _hat, local_half_gradient, objective_torch, unrolled_newton
from torch.autograd import gradgradcheck

from ttp.geometry import so3_exp
from ttp.solvers import PoseDeformSolver, PoseSolver
from ttp.solvers._inputs import prepare
from ttp.solvers._weak_perspective import State, linearise
from ttp.solvers.implicit import _pseudo_solve, rotation_gradient_to_local

F64 = torch.float64


def linear_functional(outputs, seed=0):
    """A fixed random linear function of the outputs, so every output's gradient matters."""
    g = torch.Generator().manual_seed(seed)
    return sum((torch.randn(x.shape, generator=g, dtype=F64) * x).sum() for x in outputs)


def perturbed(solution, size=1e-2):
    """The detached solution moved by a fixed small step: the unrolled iteration's start."""
    R, t, s, c = (x.detach() for x in solution)
    w = torch.full((R.shape[0], 3), size, dtype=F64)
    return (so3_exp(w) @ R, t + size, s * (1 + size), c + size)


@pytest.mark.parametrize("scale", ["joint", "std"])
@pytest.mark.parametrize("rigid", [False, True], ids=["deform", "rigid"])
@pytest.mark.parametrize("noise", [0.05, 0.0], ids=["noisy", "noise-free"])
def test_implicit_gradient_equals_unrolled_newton(scale, rigid, noise):
    """The implicit gradient w.r.t. points2d, template, basis, visibility and gamma equals
    autograd through 10 undamped Newton steps (exact Hessian) from a perturbed start, which
    converge back to the solver's solution; non-zero residuals included."""
    p = small_deform_problem(2, 12, 2, generator=torch.Generator().manual_seed(1), noise=noise)
    basis = None if rigid else p.basis
    gamma = torch.tensor(0.05, dtype=F64)
    leaves = [x.clone().requires_grad_() for x in (p.points2d, p.template, p.visibility)]
    u, T, v = leaves
    if not rigid:
        leaves += [basis.clone().requires_grad_(), gamma.clone().requires_grad_()]
        B, gm = leaves[3:]
    else:
        B, gm = None, 0.0
    out = PoseDeformSolver(gamma=gm, scale=scale)(u, T, B, v)
    assert out.converged.all()
    solution = (out.rotation, out.translation, out.scale, out.coefficients)
    implicit = torch.autograd.grad(linear_functional(solution), leaves)

    unrolled = unrolled_newton(perturbed(solution), u, T, B, v, gm, steps=10, scale_mode=scale)
    for a, b in zip(unrolled, solution, strict=True):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)  # back at the solution
    reference = torch.autograd.grad(linear_functional(unrolled), leaves)
    for name, a, b in zip(
        ("points2d", "template", "visibility", "basis", "gamma"), implicit, reference, strict=False
    ):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8, msg=name)


def test_pose_solver_gradient_equals_unrolled_newton():
    p = small_deform_problem(2, 12, 1, generator=torch.Generator().manual_seed(2), noise=0.05)
    leaves = [x.clone().requires_grad_() for x in (p.points2d, p.template, p.visibility)]
    sol = PoseSolver()(*leaves)
    assert sol.converged.all()
    c = sol.scale.new_zeros(2, 0)
    solution = (sol.rotation, sol.translation, sol.scale, c)
    implicit = torch.autograd.grad(linear_functional(solution[:3]), leaves)
    u, X, w = leaves
    unrolled = unrolled_newton(perturbed(solution), u, X, None, w, 0.0, steps=10)
    reference = torch.autograd.grad(linear_functional(unrolled[:3]), leaves)
    for a, b in zip(implicit, reference, strict=True):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8)


def test_alternate_gradient_equals_unrolled_rounds():
    """method="alternate": each round's pose solve is differentiated implicitly; autograd
    through the same rounds with every pose solve replaced by unrolled Newton agrees."""
    from ttp.solvers import RidgeDeformSolver

    p = small_deform_problem(2, 12, 2, generator=torch.Generator().manual_seed(3), noise=0.05)
    leaves = [x.clone().requires_grad_() for x in p.inputs()]
    out = PoseDeformSolver(n_iters=2, gamma=0.05, method="alternate")(*leaves)
    assert out.converged.all()
    implicit = torch.autograd.grad(
        linear_functional((out.rotation, out.translation, out.scale, out.coefficients)), leaves
    )
    u, T, B, v = leaves
    c = u.new_zeros(2, 2)
    for _ in range(2):
        shape = T + torch.einsum("knd,bk->bnd", B, c)
        pose = PoseSolver()(u, shape, v)  # only its (detached) solution is used as a start
        start = perturbed((pose.rotation, pose.translation, pose.scale, u.new_zeros(2, 0)))
        R, t, s, _ = unrolled_newton(start, u, shape, None, v, 0.0, steps=10)
        cam = type(pose.camera)(R, t, s)
        c = RidgeDeformSolver(gamma=0.05)(u, T, B, cam, v).coefficients
    reference = torch.autograd.grad(linear_functional((R, t, s, c)), leaves)
    for a, b in zip(implicit, reference, strict=True):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8)


def test_exact_hessian_equals_autograd_hessian_at_the_solution():
    """The Hessian the backward solves with is the true one of l/2 in the local coordinates
    (autograd through the objective with exp(W) = I + W + W^2/2, exact to second order)."""
    p = small_deform_problem(2, 12, 2, generator=torch.Generator().manual_seed(4), noise=0.1)
    gamma = 0.05
    out = PoseDeformSolver(gamma=gamma)(*p.inputs())
    assert out.converged.all()
    R, t, s, c = (x.detach() for x in (out.rotation, out.translation, out.scale, out.coefficients))
    data = prepare(*p.inputs(), gamma, check_values=True)
    state = State(R, t, s.log(), c)
    H = linearise(state, data).exact_hessian
    g = local_half_gradient(R, t, s, c, *p.inputs()[:3], p.visibility, gamma)
    assert g.abs().max() < 1e-12  # stationary

    def half_cost(delta):
        W = _hat(delta[:, :3])
        rotation = (torch.eye(3, dtype=F64) + W + 0.5 * W @ W) @ R
        return (
            0.5
            * objective_torch(
                rotation,
                t + delta[:, 3:5],
                s * delta[:, 5].exp(),
                c + delta[:, 6:],
                p.points2d,
                p.template,
                p.basis,
                p.visibility,
                gamma,
            ).sum()
        )

    zero = torch.zeros(2, 8, dtype=F64)
    full = torch.autograd.functional.hessian(half_cost, zero)  # (2, 8, 2, 8)
    reference = torch.stack([full[b, :, b] for b in range(2)])
    torch.testing.assert_close(H, reference, atol=1e-12, rtol=1e-10)


def test_rotation_gradient_to_local_matches_manifold_finite_differences():
    """d/dw f(exp(w) R) at w = 0 for f(R) = <G, R>, by central differences."""
    g = torch.Generator().manual_seed(5)
    R = so3_exp(torch.randn(4, 3, generator=g, dtype=F64))
    G = torch.randn(4, 3, 3, generator=g, dtype=F64)
    local = rotation_gradient_to_local(G, R)
    h = 1e-6
    eye = torch.eye(3, dtype=F64)
    fd = torch.stack(
        [
            (
                (G * (so3_exp(h * eye[i]) @ R)).sum((-1, -2))
                - (G * (so3_exp(-h * eye[i]) @ R)).sum((-1, -2))
            )
            / (2 * h)
            for i in range(3)
        ],
        -1,
    )
    torch.testing.assert_close(local, fd, atol=1e-8, rtol=1e-7)


def test_pseudo_solve():
    """A regular symmetric system is solved exactly; a singular one gets the finite
    minimum-norm (pseudo-inverse) answer."""
    g = torch.Generator().manual_seed(6)
    A = torch.randn(3, 5, 5, generator=g, dtype=F64)
    H = A @ A.transpose(-1, -2) + 0.1 * torch.eye(5, dtype=F64)
    b = torch.randn(3, 5, generator=g, dtype=F64)
    torch.testing.assert_close(
        _pseudo_solve(H, b), torch.linalg.solve(H, b.unsqueeze(-1)).squeeze(-1)
    )
    A = torch.randn(3, 5, 2, generator=g, dtype=F64)
    singular = A @ A.transpose(-1, -2)  # rank 2
    x = _pseudo_solve(singular, b)
    assert torch.isfinite(x).all()
    torch.testing.assert_close(x, (torch.linalg.pinv(singular) @ b.unsqueeze(-1)).squeeze(-1))
    torch.testing.assert_close(_pseudo_solve(torch.zeros_like(H), b), torch.zeros_like(b))


def test_second_order_gradients_are_correct_or_refused():
    """The backward solves for lambda without a graph, so a double backward through it would
    silently treat the implicit part as constant. Either the second derivative is right
    (gradgradcheck passes) or the double backward is refused with an error; never a silently
    wrong Hessian (e.g. a gradient penalty or meta-learning through the layer)."""
    p = small_deform_problem(1, 10, 1, generator=torch.Generator().manual_seed(8), noise=0.05)
    u = p.points2d.clone().requires_grad_()

    def fn(u):
        sol = PoseSolver()(u, p.template, p.visibility)
        assert sol.converged.all()
        return sol.scale

    try:
        ok = gradgradcheck(fn, (u,), raise_exception=False)
    except RuntimeError as error:  # refused: acceptable
        assert "differentiable" in str(error) or "double backward" in str(error)
        return
    assert ok, "second derivatives through the implicit backward are silently wrong"
