"""Tests for the native solve's model of the objective (``ttp.solvers._weak_perspective``).

The solve never forms the (B, D, N, 2) Jacobian: it assembles the Gauss-Newton matrix from the
data's moments (``moments``, ``lifted_jacobian``) and the implicit backward's vector-Jacobian
product in closed form (``gradient_vjp``). References: autograd through the objective restated
in plain torch (``solver_references``), at arbitrary states (not only at a minimum), for shared
and per-sample templates and bases, rigid and deformable, per-sample ridge weights.
"""

from __future__ import annotations

import pytest
import torch
from solver_references import _hat, local_half_gradient, objective_torch

from ttp.geometry import random_rotation
from ttp.solvers._inputs import prepare
from ttp.solvers._weak_perspective import State, gradient_vjp, linearise

F64 = torch.float64
CASES = ["shared", "batched template", "batched basis", "both batched", "rigid", "gamma per sample"]


def _case(name: str, seed: int = 0):
    """Inputs ``(u, T, basis, v, gamma)`` and an arbitrary state ``(R, t, s, c)``: random
    points and visibilities, not a solution, so every residual term is exercised."""
    g = torch.Generator().manual_seed(seed)
    batch, n, k = 3, 9, 0 if name == "rigid" else 2

    def randn(*shape):
        return torch.randn(*shape, generator=g, dtype=F64)

    T = randn(batch, n, 3) if name in ("batched template", "both batched") else randn(n, 3)
    per_sample = name in ("batched basis", "both batched")
    basis = randn(batch, k, n, 3) if per_sample else randn(k, n, 3)
    u, v = randn(batch, n, 2), torch.rand(batch, n, generator=g, dtype=F64)
    gamma = torch.rand(batch, generator=g, dtype=F64) if name == "gamma per sample" else 0.3
    R = random_rotation(batch, generator=g, dtype=F64)
    state = (R, randn(batch, 2), 0.5 + torch.rand(batch, generator=g, dtype=F64), randn(batch, k))
    return (u, T, None if k == 0 else basis, v, gamma), state


def _half_cost(delta, state, inputs):
    """l/2 at the state moved by ``delta`` (rotation by exp to second order)."""
    R, t, s, c = state
    W = _hat(delta[:, :3])
    rotation = (torch.eye(3, dtype=F64) + W + 0.5 * W @ W) @ R
    moved = (rotation, t + delta[:, 3:5], s * delta[:, 5].exp(), c + delta[:, 6:])
    return 0.5 * objective_torch(*moved, *inputs)


@pytest.mark.parametrize("name", CASES)
def test_linearisation_equals_autograd_at_any_state(name):
    """Cost, Gauss-Newton matrix J^T V J (+ gamma), gradient and exact Hessian at a state that
    is not a minimum equal those of autograd through the objective."""
    inputs, state = _case(name)
    R, t, s, c = state
    batch, k = c.shape
    lin = linearise(State(R, t, s.log(), c), prepare(*inputs, check_values=True))
    torch.testing.assert_close(lin.cost, objective_torch(*state, *inputs), rtol=1e-12, atol=0)
    g = local_half_gradient(*state, *inputs)
    torch.testing.assert_close(lin.gradient, -g.detach(), rtol=1e-10, atol=1e-12)

    def projections(delta):  # (B, N, 2), the model's prediction, for the Jacobian
        W = _hat(delta[:, :3])
        X = inputs[1].expand(batch, *inputs[1].shape[-2:])
        if k:
            eq = "knd,bk->bnd" if inputs[2].ndim == 3 else "bknd,bk->bnd"
            X = X + torch.einsum(eq, inputs[2], c + delta[:, 6:])
        Y = X @ ((torch.eye(3, dtype=F64) + W) @ R).mT
        return (s * delta[:, 5].exp())[:, None, None] * Y[..., :2] + (t + delta[:, 3:5])[:, None]

    zero = torch.zeros(batch, 6 + k, dtype=F64)
    J = torch.autograd.functional.jacobian(projections, zero)  # (B, N, 2, B, D)
    J = torch.stack([J[b, :, :, b] for b in range(batch)])  # samples are independent
    v = inputs[3]
    gauss_newton = torch.einsum("bnep,bn,bneq->bpq", J, v, J)
    gamma = torch.as_tensor(inputs[4], dtype=F64).reshape(-1, 1)
    gauss_newton[:, 6:, 6:] += gamma[..., None] * torch.eye(k, dtype=F64)
    torch.testing.assert_close(lin.hessian, gauss_newton, rtol=1e-10, atol=1e-12)

    exact = torch.stack(
        [
            torch.autograd.functional.hessian(
                lambda d, b=b: _half_cost(
                    d[None], [x[b : b + 1] for x in state], _sample(inputs, b)
                ).sum(),
                zero[b],
            )
            for b in range(batch)
        ]
    )
    torch.testing.assert_close(lin.exact_hessian, exact, rtol=1e-10, atol=1e-11)


def _sample(inputs, b):
    """The inputs of sample ``b`` alone (shared template or basis stay shared)."""
    u, T, basis, v, gamma = inputs
    one = slice(b, b + 1)
    T = T[one] if T.ndim == 3 else T
    if basis is not None and basis.ndim == 4:
        basis = basis[one]
    gamma = gamma[one] if isinstance(gamma, torch.Tensor) else gamma
    return u[one], T, basis, v[one], gamma


@pytest.mark.parametrize("name", CASES)
def test_gradient_vjp_equals_autograd(name):
    """The closed-form derivatives of -lambda^T g with respect to u, v, template, basis,
    gamma and the state's translation and log-scale equal autograd through the gradient."""
    inputs, state = _case(name, seed=1)
    R, t, s, c = state
    batch, k = c.shape
    direction = torch.randn(batch, 6 + k, generator=torch.Generator().manual_seed(2), dtype=F64)
    u, T, basis, v, gamma = inputs
    gamma_t = torch.as_tensor(gamma, dtype=F64)
    leaves = [x.clone().requires_grad_() for x in (u, v, T, gamma_t, t, s.log())]
    lu, lv, lT, lg, lt, lls = leaves
    lB = None if basis is None else basis.clone().requires_grad_()
    g = local_half_gradient(R, lt, lls.exp(), c, lu, lT, lB, lv, lg)
    wanted = leaves + ([lB] if lB is not None else [])
    found = torch.autograd.grad(g, wanted, grad_outputs=-direction, allow_unused=True)
    names = ("points2d", "visibility", "template", "gamma", "translation", "log_scale", "basis")
    reference = dict(zip(names[: len(found)], found, strict=True))

    data = prepare(u, T, basis, v, gamma_t, check_values=True)
    closed = gradient_vjp(State(R, t, s.log(), c), data, direction)
    for field, ref in reference.items():
        ours = getattr(closed, field)
        ref = torch.zeros_like(ours) if ref is None else ref
        torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-12, msg=field)


@pytest.mark.parametrize("batched", [False, True], ids=["shared", "per sample"])
def test_empty_batch_backward(batched):
    """B = 0: the solve and its backward give empty outputs and zero-size or zero gradients."""
    from ttp.solvers import PoseDeformSolver

    g = torch.Generator().manual_seed(3)
    T = torch.randn(0, 9, 3, dtype=F64) if batched else torch.randn(9, 3, generator=g, dtype=F64)
    basis = torch.randn(2, 9, 3, generator=g, dtype=F64).requires_grad_()
    u = torch.zeros(0, 9, 2, dtype=F64, requires_grad=True)
    T = T.requires_grad_()
    out = PoseDeformSolver(gamma=0.1)(u, T, basis)
    assert out.rotation.shape == (0, 3, 3) and out.coefficients.shape == (0, 2)
    loss = out.rotation.sum() + out.coefficients.sum() + out.vertices.sum()
    gu, gT, gB = torch.autograd.grad(loss, (u, T, basis), allow_unused=True)
    assert gu.shape == u.shape
    for grad in (gT, gB):
        assert grad is None or bool((grad == 0).all())


def test_float32_linearisation_matches_float64():
    """In float32 the model agrees with the float64 one to float32 rounding (the Gram-matrix
    assembly loses no more than the direct sums)."""
    inputs, state = _case("shared", seed=5)
    R, t, s, c = state
    lin64 = linearise(State(R, t, s.log(), c), prepare(*inputs, check_values=True))
    cast = [x.float() if isinstance(x, torch.Tensor) else x for x in inputs]
    lin32 = linearise(
        State(R.float(), t.float(), s.log().float(), c.float()),
        prepare(*cast, check_values=True),
    )
    for a, b in zip(lin32, lin64, strict=True):
        scale = b.abs().max()
        assert (a.double() - b).abs().max() <= 1e-5 * scale
