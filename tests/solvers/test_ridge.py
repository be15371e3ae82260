"""Tests for ``ttp.solvers.RidgeDeformSolver``: the closed-form coefficients for a fixed camera.

Reference: ``numpy.linalg.lstsq`` of the stacked ridge system ``[sqrt(v) M; sqrt(gamma) I] c =
[sqrt(v) r0; 0]`` (``solver_references.ridge_lstsq``), which never forms the normal equations.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from solver_builders import deform_problem, random_points, small_deform_problem
from solver_references import objective_torch, ridge_lstsq
from torch.autograd import gradcheck

from ttp.geometry import ShapeError, WeakPerspectiveCamera
from ttp.solvers import RidgeDeformSolver

F64 = torch.float64


def problem(dtype=F64, *, batch=3, n=15, k=3, noise=0.02, seed=0):
    g = torch.Generator().manual_seed(seed)
    return small_deform_problem(batch, n, k, generator=g, dtype=dtype, noise=noise)


# ----------------------------------------------------------------------------------------------
# values
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("gamma", [0.0, 1e-3, 0.1, 10.0])
@pytest.mark.parametrize("weighted", [False, True], ids=["unweighted", "weighted"])
def test_matches_lstsq_of_stacked_system(dtype, gamma, weighted):
    p = problem(dtype)
    v = p.visibility if weighted else None
    c = RidgeDeformSolver(gamma=gamma)(p.points2d, p.template, p.basis, p.camera, v).coefficients
    expected = ridge_lstsq(p.points2d, p.template, p.basis, *p.camera_tuple(), v, gamma)
    rtol = 1e-10 if dtype == F64 else 2e-4
    np.testing.assert_allclose(c.double().numpy(), expected, rtol=rtol, atol=rtol)


def test_matches_lstsq_with_batched_template_basis_and_gamma():
    """Per-sample template (B, N, 3), basis (B, K, N, 3) and gamma (B,)."""
    g = torch.Generator().manual_seed(3)
    p = problem(batch=3)
    T = p.template + 0.1 * torch.randn(3, *p.template.shape, generator=g, dtype=F64)
    basis = p.basis + 0.1 * torch.randn(3, *p.basis.shape, generator=g, dtype=F64)
    gamma = torch.tensor([0.0, 0.05, 2.0], dtype=F64)
    c = RidgeDeformSolver(gamma=gamma)(p.points2d, T, basis, p.camera, p.visibility).coefficients
    for b in range(3):
        expected = ridge_lstsq(
            p.points2d[b : b + 1],
            T[b],
            basis[b],
            *(x[b : b + 1] for x in p.camera_tuple()),
            p.visibility[b : b + 1],
            float(gamma[b]),
        )
        np.testing.assert_allclose(c[b : b + 1].numpy(), expected, rtol=1e-10, atol=1e-12)


def test_is_the_minimiser_of_the_objective():
    """The gradient of l in c vanishes at the solution, and l grows in every direction."""
    p = problem()
    gamma = 0.05
    c = RidgeDeformSolver(gamma=gamma)(
        p.points2d, p.template, p.basis, p.camera, p.visibility
    ).coefficients
    c = c.detach().requires_grad_()
    args = (p.points2d, p.template, p.basis, p.visibility, gamma)
    cost = objective_torch(p.rotation, p.translation, p.scale, c, *args)
    (grad,) = torch.autograd.grad(cost.sum(), c)
    assert grad.abs().max() < 1e-12
    g = torch.Generator().manual_seed(1)
    for _ in range(5):
        d = 1e-3 * torch.randn(c.shape, generator=g, dtype=F64)
        moved = objective_torch(p.rotation, p.translation, p.scale, c.detach() + d, *args)
        assert (moved > cost.detach()).all()


def test_noise_free_recovers_coefficients_exactly(dtype):
    g = torch.Generator().manual_seed(0)
    T = random_points(40, generator=g)
    basis = 0.2 * torch.randn(4, 40, 3, generator=g, dtype=F64)
    p = deform_problem(16, T, basis, generator=g, dtype=dtype, coefficient_std=2.0)
    c = RidgeDeformSolver(gamma=0.0)(p.points2d, p.template, p.basis, p.camera).coefficients
    atol = 1e-10 if dtype == F64 else 1e-3
    torch.testing.assert_close(c, p.coefficients, atol=atol, rtol=0)


@given(
    gamma=st.floats(0.0, 100.0),
    seed=st.integers(0, 2**16),
    k=st.integers(1, 4),
    invisible=st.floats(0.0, 0.8),
)
def test_property_matches_lstsq(gamma, seed, k, invisible):
    g = torch.Generator().manual_seed(seed)
    p = small_deform_problem(2, 12, k, generator=g, noise=0.05)
    v = p.visibility * (torch.rand(p.visibility.shape, generator=g, dtype=F64) > invisible)
    c = RidgeDeformSolver(gamma=gamma)(p.points2d, p.template, p.basis, p.camera, v).coefficients
    expected = ridge_lstsq(p.points2d, p.template, p.basis, *p.camera_tuple(), v, gamma)
    np.testing.assert_allclose(c.numpy(), expected, rtol=1e-7, atol=1e-9)


def test_invisible_mode_without_ridge_is_finite():
    """gamma = 0 and a mode that moves only invisible points: the normal matrix is singular;
    the solve stays finite (its relative jitter) and gives that mode a zero coefficient."""
    p = problem(batch=2, n=12, k=2)
    basis = p.basis.clone()
    basis[1, :6] = 0.0  # mode 1 moves only points 6..11
    v = p.visibility.clone()
    v[:, 6:] = 0.0
    u = p.points2d.clone().requires_grad_()
    c = RidgeDeformSolver(gamma=0.0)(u, p.template, basis, p.camera, v).coefficients
    assert torch.isfinite(c).all()
    assert c[:, 1].abs().max() < 1e-6
    c.sum().backward()
    assert torch.isfinite(u.grad).all()


def test_all_invisible_is_finite_and_zero():
    p = problem(batch=2)
    leaves = [x.clone().requires_grad_() for x in (p.points2d, p.template, p.basis)]
    v = torch.zeros_like(p.visibility, requires_grad=True)
    c = RidgeDeformSolver(gamma=0.0)(*leaves, p.camera, v).coefficients
    assert torch.isfinite(c).all() and c.abs().max() == 0
    c.sum().backward()
    for x in (*leaves, v):
        assert torch.isfinite(x.grad).all()


# ----------------------------------------------------------------------------------------------
# shapes, dtype, device, batching
# ----------------------------------------------------------------------------------------------


def test_shape_dtype_device(dtype, device):
    p = problem(dtype, batch=4, k=3).to(dtype, device)
    c = RidgeDeformSolver(gamma=0.1)(
        p.points2d, p.template, p.basis, p.camera, p.visibility
    ).coefficients
    assert c.shape == (4, 3)
    assert c.dtype == dtype and c.device == device


def test_batched_equals_looped(dtype, tol):
    p = problem(dtype, batch=5)
    c = RidgeDeformSolver(gamma=0.05)(
        p.points2d, p.template, p.basis, p.camera, p.visibility
    ).coefficients
    for b in range(5):
        cam = WeakPerspectiveCamera(*(x[b : b + 1] for x in p.camera_tuple()))
        alone = RidgeDeformSolver(gamma=0.05)(
            p.points2d[b : b + 1], p.template, p.basis, cam, p.visibility[b : b + 1]
        ).coefficients
        torch.testing.assert_close(c[b : b + 1], alone, **tol)


def test_unbatched_and_expanded_template_and_basis_agree(dtype, tol):
    p = problem(dtype, batch=3)
    solver = RidgeDeformSolver(gamma=0.05)
    c = solver(p.points2d, p.template, p.basis, p.camera, p.visibility).coefficients
    c_b = solver(
        p.points2d,
        p.template.expand(3, *p.template.shape),
        p.basis.expand(3, *p.basis.shape),
        p.camera,
        p.visibility,
    ).coefficients
    torch.testing.assert_close(c, c_b, **tol)


def test_output_has_the_fields_of_every_solver(dtype, tol):
    """The SolverOutput of the ridge solve: the given camera, the deformed template, its
    projection and the objective there, zero iterations, converged."""
    p = problem(dtype, batch=3)
    out = RidgeDeformSolver(gamma=0.05)(p.points2d, p.template, p.basis, p.camera, p.visibility)
    torch.testing.assert_close(out.rotation, p.camera.rotation)
    vertices = p.template + torch.einsum("bk,knd->bnd", out.coefficients, p.basis)
    torch.testing.assert_close(out.vertices, vertices, **tol)
    torch.testing.assert_close(out.projected, p.camera.project(vertices), **tol)
    residual = (p.visibility * ((out.projected - p.points2d) ** 2).sum(-1)).sum(-1)
    torch.testing.assert_close(out.cost, residual + 0.05 * (out.coefficients**2).sum(-1), **tol)
    assert out.iterations.tolist() == [0, 0, 0] and out.converged.all()


def test_float32_matches_float64():
    p = problem()
    c64 = RidgeDeformSolver(gamma=0.05)(
        p.points2d, p.template, p.basis, p.camera, p.visibility
    ).coefficients
    q = p.to(torch.float32)
    c32 = RidgeDeformSolver(gamma=0.05)(
        q.points2d, q.template, q.basis, q.camera, q.visibility
    ).coefficients
    torch.testing.assert_close(c32.double(), c64, atol=1e-4, rtol=1e-4)


def test_is_a_module_without_parameters():
    solver = RidgeDeformSolver(gamma=0.1)
    assert isinstance(solver, torch.nn.Module)
    assert list(solver.parameters()) == []


# ----------------------------------------------------------------------------------------------
# gradients
# ----------------------------------------------------------------------------------------------


def test_gradcheck_every_input():
    """float64 gradcheck w.r.t. points2d, template, basis, visibility, the camera (rotation,
    translation, scale) and a tensor gamma."""
    p = problem(batch=2, n=8, k=2)
    inputs = [
        x.clone().requires_grad_()
        for x in (
            p.points2d,
            p.template,
            p.basis,
            p.visibility,
            p.rotation,
            p.translation,
            p.scale,
            torch.tensor(0.05, dtype=F64),
        )
    ]

    def fn(u, T, B, v, R, t, s, gamma):
        return RidgeDeformSolver(gamma=gamma)(
            u, T, B, WeakPerspectiveCamera(R, t, s), v
        ).coefficients

    assert gradcheck(fn, inputs)


def test_gradcheck_per_sample_gamma():
    p = problem(batch=2, n=8, k=2)
    gamma = torch.tensor([0.01, 0.5], dtype=F64, requires_grad=True)

    def fn(gamma):
        return RidgeDeformSolver(gamma=gamma)(
            p.points2d, p.template, p.basis, p.camera, p.visibility
        ).coefficients

    assert gradcheck(fn, (gamma,))


# ----------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------


@pytest.fixture
def ridge_inputs():
    return problem(batch=2, n=12, k=2)


def test_error_camera_not_a_camera(ridge_inputs):
    p = ridge_inputs
    with pytest.raises(TypeError, match=r"camera: expected a WeakPerspectiveCamera, got tuple"):
        RidgeDeformSolver()(p.points2d, p.template, p.basis, p.camera_tuple(), p.visibility)


def test_error_basis_none(ridge_inputs):
    p = ridge_inputs
    with pytest.raises(TypeError, match=r"basis: expected a \(K, N, 3\) tensor, got None"):
        RidgeDeformSolver()(p.points2d, p.template, None, p.camera, p.visibility)


def test_error_camera_batch_mismatch(ridge_inputs):
    p = ridge_inputs
    cam = WeakPerspectiveCamera(p.rotation[:1], p.translation[:1], p.scale[:1])
    with pytest.raises(ValueError, match=r"camera: expected 2 cameras like points2d, got 1"):
        RidgeDeformSolver()(p.points2d, p.template, p.basis, cam, p.visibility)


def test_camera_of_another_dtype_is_cast(ridge_inputs):
    """A float32 camera with float64 points is cast to float64 like the other inputs (it used
    to fail deep inside the solve with a bare RuntimeError)."""
    p = ridge_inputs
    cam32 = WeakPerspectiveCamera(*(x.float() for x in p.camera_tuple()))
    cam64 = WeakPerspectiveCamera(*(x.float().double() for x in p.camera_tuple()))
    a = RidgeDeformSolver()(p.points2d, p.template, p.basis, cam32, p.visibility)
    b = RidgeDeformSolver()(p.points2d, p.template, p.basis, cam64, p.visibility)
    assert a.coefficients.dtype == torch.float64
    torch.testing.assert_close(a.coefficients, b.coefficients, rtol=0, atol=0)


@pytest.mark.parametrize(
    ("name", "make", "match"),
    [
        ("points2d", lambda p: p.points2d[..., :1], r"points2d: expected shape \(B, N, 2\)"),
        (
            "template",
            lambda p: p.template[:5],
            r"template: expected shape \(N, 3\) or \(B, N, 3\) with B=2, N=12, got \(5, 3\)",
        ),
        (
            "basis",
            lambda p: p.basis[0],
            r"basis: expected shape \(K, N, 3\) or \(B, K, N, 3\) with B=2, N=12, got \(12, 3\)",
        ),
        (
            "visibility",
            lambda p: p.visibility[:, :4],
            r"visibility: expected shape \(B, N\) with B=2, N=12, got \(2, 4\)",
        ),
    ],
)
def test_error_shapes(ridge_inputs, name, make, match):
    p = ridge_inputs
    args = {
        "points2d": p.points2d,
        "template": p.template,
        "basis": p.basis,
        "visibility": p.visibility,
    }
    args[name] = make(p)
    with pytest.raises(ShapeError, match=match):
        RidgeDeformSolver()(camera=p.camera, **args)


@pytest.mark.parametrize("gamma", [-1e-3, float("nan")])
def test_error_gamma_invalid_float(ridge_inputs, gamma):
    p = ridge_inputs
    with pytest.raises(ValueError, match=r"gamma: expected a (finite )?non-negative ridge weight"):
        RidgeDeformSolver(gamma=gamma)(p.points2d, p.template, p.basis, p.camera, p.visibility)


def test_error_gamma_negative_tensor(ridge_inputs):
    p = ridge_inputs
    gamma = torch.tensor([0.1, -0.1], dtype=F64)
    with pytest.raises(ValueError, match=r"gamma: expected a (finite )?non-negative ridge weight"):
        RidgeDeformSolver(gamma=gamma)(p.points2d, p.template, p.basis, p.camera, p.visibility)


def test_error_values(ridge_inputs):
    p = ridge_inputs
    with pytest.raises(ValueError, match=r"visibility: expected values in \[0, 1\]"):
        RidgeDeformSolver()(p.points2d, p.template, p.basis, p.camera, p.visibility + 1)
    bad = p.template.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"template: expected finite values"):
        RidgeDeformSolver()(p.points2d, bad, p.basis, p.camera, p.visibility)
