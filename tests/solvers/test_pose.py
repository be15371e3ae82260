"""Tests for ``ttp.solvers.PoseSolver``: the rigid weak-perspective pose.

References: ``scipy.optimize.least_squares`` on the same objective from 20 random starts
(``solver_references.scipy_multistart``); the ground truth of noise-free views; finite
differences (``gradcheck``) through the whole solve.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from builders import HARD_ANGLES, rotations_at
from hypothesis import assume, given
from hypothesis import strategies as st
from solver_builders import (
    DEGENERATE_CASES,
    degenerate_problem,
    icosphere_template,
    random_points,
    rigid_problem,
)
from solver_references import fixed_similarity_torch, objective_torch, scipy_multistart
from torch.autograd import gradcheck

from ttp.geometry import (
    ShapeError,
    WeakPerspectiveCamera,
    geodesic_distance,
    quaternion_to_matrix,
)
from ttp.solvers import PoseSolver, SolverOutput
from ttp.solvers._weak_perspective import closed_form_pose

F64 = torch.float64
DEG = math.pi / 180
THESEUS_NUMPY_WARNING = "ignore:__array__ implementation doesn't accept a copy:DeprecationWarning"
POSE_FIELDS = (
    "rotation",
    "translation",
    "scale",
    "coefficients",
    "vertices",
    "projected",
    "cost",
    "converged",
    "iterations",
)


def small_problem(dtype=F64, *, batch=4, n=12, noise=0.02, weighted=True, seed=0):
    g = torch.Generator().manual_seed(seed)
    X = random_points(n, generator=g)
    return rigid_problem(
        batch, X, generator=g, dtype=dtype, noise=noise, random_visibility=weighted
    )


def assert_in_so3(R: torch.Tensor, atol: float) -> None:
    eye = torch.eye(3, dtype=R.dtype, device=R.device).expand_as(R)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, atol=atol, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones_like(R[:, 0, 0]), atol=atol, rtol=0)


def solution_tensors(sol: SolverOutput) -> tuple[torch.Tensor, ...]:
    return sol.rotation, sol.translation, sol.scale, sol.projected, sol.cost


# ----------------------------------------------------------------------------------------------
# output
# ----------------------------------------------------------------------------------------------


def test_output_fields_shapes_dtype_device(dtype, device):
    p = small_problem(dtype, batch=3, n=10).to(dtype, device)
    sol = PoseSolver()(p.points2d, p.template, p.visibility)
    assert tuple(f.name for f in dataclasses.fields(SolverOutput)) == POSE_FIELDS
    shapes = {
        "rotation": (3, 3, 3),
        "translation": (3, 2),
        "scale": (3,),
        "coefficients": (3, 0),
        "vertices": (3, 10, 3),
        "projected": (3, 10, 2),
        "cost": (3,),
        "converged": (3,),
        "iterations": (3,),
    }
    for name, shape in shapes.items():
        x = getattr(sol, name)
        assert x.shape == shape, name
        assert x.device == device, name
    for name in ("rotation", "translation", "scale", "projected", "cost"):
        assert getattr(sol, name).dtype == dtype, name
    assert sol.converged.dtype == torch.bool
    assert sol.iterations.dtype == torch.int64
    assert sol.converged.all()
    assert isinstance(sol.camera, WeakPerspectiveCamera)
    with pytest.raises(dataclasses.FrozenInstanceError):
        sol.cost = sol.cost  # frozen


def test_solution_is_consistent(dtype, tol):
    """rotation in SO(3), scale > 0, projected = camera projection of the points, cost = l."""
    p = small_problem(dtype, batch=6)
    sol = PoseSolver()(p.points2d, p.template, p.visibility)
    assert_in_so3(sol.rotation, atol=1e-5 if dtype == torch.float32 else 1e-12)
    assert (sol.scale > 0).all()
    X = p.template.expand(6, *p.template.shape)
    torch.testing.assert_close(sol.projected, sol.camera.project(X), **tol)
    cost = objective_torch(
        sol.rotation,
        sol.translation,
        sol.scale,
        sol.scale.new_zeros(6, 0),
        p.points2d,
        p.template,
        None,
        p.visibility,
        0.0,
    )
    torch.testing.assert_close(sol.cost, cost, **tol)
    assert (sol.iterations >= 1).all() and (sol.iterations <= 100).all()


def test_is_a_module_without_parameters():
    solver = PoseSolver()
    assert isinstance(solver, torch.nn.Module)
    assert list(solver.parameters()) == []


# ----------------------------------------------------------------------------------------------
# against references
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scale", ["joint", "std"])
@pytest.mark.parametrize("noise", [0.02, 0.1])
def test_cost_not_above_scipy_multistart(scale, noise):
    """The solver's cost is at most the best of 20 scipy least-squares runs from random starts
    (small N, noisy, random weights), to a relative 1e-9; at small noise the minimiser is the
    same too."""
    p = small_problem(batch=2, n=10, noise=noise, seed=11)
    sol = PoseSolver(scale=scale)(p.points2d, p.template, p.visibility)
    assert sol.converged.all()
    for b in range(2):
        ref = scipy_multistart(
            p.points2d[b], p.template, None, p.visibility[b], 0.0, scale_mode=scale, seed=b
        )
        assert sol.cost[b].item() <= ref.cost * (1 + 1e-9) + 1e-14, (b, ref.costs)
        if noise == 0.02:
            angle = geodesic_distance(sol.rotation[b], torch.as_tensor(ref.rotation))
            assert angle < 1e-6
            assert abs(sol.scale[b].item() - ref.scale) < 1e-6


def test_closed_form_start_is_exact_on_noise_free_data(dtype):
    """The affine fit projected onto scaled rotations recovers (R, t, s) exactly from noise-free
    views, with weights too (zero weight on garbage points)."""
    g = torch.Generator().manual_seed(0)
    X = random_points(30, generator=g)
    p = rigid_problem(64, X, generator=g, dtype=dtype, outliers=0.3)
    X_b = p.template.expand(64, *p.template.shape)
    R, t, s = closed_form_pose(p.points2d, X_b, p.visibility)
    atol = 1e-10 if dtype == F64 else 1e-4
    assert geodesic_distance(R, p.rotation).max() < atol
    torch.testing.assert_close(t, p.translation, atol=atol, rtol=0)
    torch.testing.assert_close(s, p.scale, atol=atol, rtol=0)


def test_closed_form_solve_stops_after_one_iteration_on_noise_free_data():
    g = torch.Generator().manual_seed(0)
    p = rigid_problem(16, random_points(20, generator=g), generator=g)
    sol = PoseSolver(max_iters=1)(p.points2d, p.template)
    assert sol.converged.all() and (sol.iterations == 1).all()
    assert geodesic_distance(sol.rotation, p.rotation).max() < 1e-12


# ----------------------------------------------------------------------------------------------
# robustness
# ----------------------------------------------------------------------------------------------


def test_robustness_noise_free_recovers_every_view_exactly(record_property):
    """500 uniformly random views (upside down included) of the 642-vertex template, float64:
    the exact pose for 100% of them."""
    g = torch.Generator().manual_seed(0)
    p = rigid_problem(500, icosphere_template(), generator=g)
    sol = PoseSolver()(p.points2d, p.template)
    error = geodesic_distance(sol.rotation, p.rotation)
    record_property("rigid_noise_free_max_rotation_error_rad", float(error.max()))
    assert sol.converged.all()
    assert error.max() < 1e-8
    torch.testing.assert_close(sol.scale, p.scale, atol=1e-10, rtol=0)
    torch.testing.assert_close(sol.translation, p.translation, atol=1e-10, rtol=0)


def test_robustness_noise_free_float32(record_property):
    g = torch.Generator().manual_seed(1)
    p = rigid_problem(200, icosphere_template(), generator=g, dtype=torch.float32)
    sol = PoseSolver()(p.points2d, p.template)
    error = geodesic_distance(sol.rotation.double(), p.rotation.double())
    record_property("rigid_noise_free_float32_max_rotation_error_rad", float(error.max()))
    assert sol.converged.all()
    assert error.max() < 1e-5


def test_robustness_outliers(record_property):
    """30% of the points replaced by uniform garbage with zero visibility, noise 0.01 on the
    rest: at least 99% of 500 views within 2 degrees."""
    g = torch.Generator().manual_seed(2)
    p = rigid_problem(500, icosphere_template(), generator=g, noise=0.01, outliers=0.3)
    sol = PoseSolver()(p.points2d, p.template, p.visibility)
    error = geodesic_distance(sol.rotation, p.rotation)
    within = (error < 2 * DEG).double().mean().item()
    record_property("rigid_outliers_within_2deg", within)
    assert within >= 0.99
    assert sol.converged.double().mean() >= 0.99


@pytest.mark.parametrize("noise", [1e-8, 1e-6])
def test_near_exact_data_converges(noise, record_property):
    """Views with tiny noise are well posed and the solver reaches their minimum: every sample
    must say converged (and be accurate to the noise level)."""
    g = torch.Generator().manual_seed(12)
    p = rigid_problem(200, icosphere_template(), generator=g, noise=noise)
    sol = PoseSolver()(p.points2d, p.template)
    error = geodesic_distance(sol.rotation, p.rotation)
    record_property(f"near_exact_{noise:g}_converged", float(sol.converged.double().mean()))
    assert error.max() < 1e3 * noise
    assert sol.converged.all(), (
        f"{int((~sol.converged).sum())} of 200 not converged, "
        f"iterations {sol.iterations[~sol.converged].tolist()}, cost {sol.cost[~sol.converged]}"
    )


@pytest.mark.parametrize("angle", HARD_ANGLES)
def test_hard_angles_recovered_with_finite_gradients(angle):
    g = torch.Generator().manual_seed(3)
    X = random_points(15, generator=g)
    R = rotations_at([angle] * 3, generator=g)
    cam = WeakPerspectiveCamera(
        R, 0.1 * torch.ones(3, 2, dtype=F64), torch.full((3,), 0.7, dtype=F64)
    )
    u = cam.project(X.expand(3, 15, 3)).requires_grad_()
    X = X.clone().requires_grad_()
    sol = PoseSolver()(u, X)
    assert sol.converged.all()
    assert geodesic_distance(sol.rotation, R).max() < 1e-10
    sum(x.sum() for x in solution_tensors(sol)).backward()
    assert torch.isfinite(u.grad).all() and torch.isfinite(X.grad).all()


@given(
    quaternion=st.tuples(*(st.floats(-1.0, 1.0) for _ in range(4))),
    scale=st.floats(0.05, 5.0),
    shift=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)),
)
def test_property_noise_free_pose_is_recovered(quaternion, scale, shift):
    q = torch.tensor(quaternion, dtype=F64)
    assume(q.norm() > 0.1)
    R = quaternion_to_matrix(q / q.norm())[None]
    X = random_points(20, generator=torch.Generator().manual_seed(5))
    cam = WeakPerspectiveCamera(
        R, torch.tensor([shift], dtype=F64), torch.tensor([scale], dtype=F64)
    )
    sol = PoseSolver()(cam.project(X[None]), X)
    assert sol.converged.all()
    assert geodesic_distance(sol.rotation, R).max() < 1e-9
    assert abs(sol.scale.item() / scale - 1) < 1e-10


def test_std_scale_is_biased_on_exact_rigid_data(record_property):
    """Record (no strong claim) that the paper's fixed scale misses the pose of exact rigid
    views that the joint scale recovers; the joint cost never exceeds the std one."""
    g = torch.Generator().manual_seed(4)
    p = rigid_problem(100, icosphere_template(), generator=g)
    joint = PoseSolver()(p.points2d, p.template)
    std = PoseSolver(scale="std")(p.points2d, p.template)
    error = geodesic_distance(std.rotation, p.rotation) / DEG
    ratio = std.scale / p.scale
    record_property("std_rotation_error_deg_median", float(error.median()))
    record_property("std_rotation_error_deg_max", float(error.max()))
    record_property("std_scale_ratio_range", (float(ratio.min()), float(ratio.max())))
    assert geodesic_distance(joint.rotation, p.rotation).max() < 1e-8
    assert (joint.cost <= std.cost + 1e-12).all()
    assert torch.isfinite(std.rotation).all() and std.converged.all()
    # the std scale is the pooled std of u (the paper's fixed value), not the true scale
    _, s_fixed = fixed_similarity_torch(p.points2d, None)
    torch.testing.assert_close(std.scale, s_fixed)


@pytest.mark.parametrize("init", ["random", "identity"])
def test_other_inits(init, record_property):
    """``random`` and ``identity`` starts: reproducible with a generator; on noise-free views
    every sample that reports convergence to a zero cost has the exact pose, and ``random``
    (the original code's start) finds it for most views."""
    g = torch.Generator().manual_seed(6)
    p = rigid_problem(32, random_points(20, generator=g), generator=g)
    solver = PoseSolver(init=init, generator=torch.Generator().manual_seed(0))
    sol = solver(p.points2d, p.template)
    again = PoseSolver(init=init, generator=torch.Generator().manual_seed(0))(
        p.points2d, p.template
    )
    torch.testing.assert_close(sol.rotation, again.rotation, rtol=0, atol=0)
    error = geodesic_distance(sol.rotation, p.rotation)
    exact = sol.converged & (sol.cost < 1e-20)
    record_property(f"init_{init}_exact_fraction", float((error < 1e-8).double().mean()))
    assert (error[exact] < 1e-8).all()
    assert torch.isfinite(sol.rotation).all()
    if init == "random":
        assert (error < 1e-8).double().mean() >= 0.9


def test_max_iters_is_respected_and_reported():
    """One iteration from the identity cannot reach the solution: it says so."""
    g = torch.Generator().manual_seed(7)
    p = rigid_problem(8, random_points(20, generator=g), generator=g)
    sol = PoseSolver(init="identity", max_iters=1)(p.points2d, p.template)
    assert (sol.iterations == 1).all()
    assert not sol.converged.any()
    assert torch.isfinite(sol.rotation).all()


# ----------------------------------------------------------------------------------------------
# degenerate input
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", DEGENERATE_CASES)
@pytest.mark.parametrize("scale", ["joint", "std"])
def test_degenerate_input(case, scale):
    """A degenerate sample next to a good one: every output and the gradient of their sum
    w.r.t. points2d, points3d and weights finite; converged False for it only, and the good
    sample solved as if alone."""
    p, degenerate = degenerate_problem(generator=torch.Generator().manual_seed(13), cases=(case,))
    leaves = [x.clone().requires_grad_() for x in (p.points2d, p.template, p.visibility)]
    solver = PoseSolver(scale=scale)
    sol = solver(*leaves)
    for x in solution_tensors(sol):
        assert torch.isfinite(x).all()
    sum(x.sum() for x in solution_tensors(sol)).backward()
    for name, x in zip(("points2d", "points3d", "weights"), leaves, strict=True):
        assert torch.isfinite(x.grad).all(), f"gradient of {name}"
    assert sol.converged.tolist() == (~degenerate).tolist()
    alone = solver(p.points2d[:1], p.template[:1], p.visibility[:1])
    for x, y in zip(solution_tensors(sol), solution_tensors(alone), strict=True):
        torch.testing.assert_close(x[:1], y, atol=1e-10, rtol=1e-8)


def test_four_points_are_enough():
    """Four visible points in general position determine the rigid pose (the boundary of the
    effective-point test)."""
    g = torch.Generator().manual_seed(14)
    p = rigid_problem(4, random_points(10, generator=g), generator=g, outliers=0.6)
    assert ((p.visibility > 0).sum(-1) == 4).all()
    sol = PoseSolver()(p.points2d, p.template, p.visibility)
    assert sol.converged.all()
    assert geodesic_distance(sol.rotation, p.rotation).max() < 1e-8


# ----------------------------------------------------------------------------------------------
# equivariance, batching
# ----------------------------------------------------------------------------------------------


def test_equivariance(tol):
    """Shifting u shifts t; scaling u scales s and t; rotating the points by Q composes the
    rotation with Q^T."""
    p = small_problem(batch=3, noise=0.05)
    base = PoseSolver()(p.points2d, p.template, p.visibility)
    d = torch.tensor([0.3, -0.2], dtype=F64)
    shifted = PoseSolver()(p.points2d + d, p.template, p.visibility)
    torch.testing.assert_close(shifted.translation, base.translation + d)
    torch.testing.assert_close(shifted.rotation, base.rotation)
    scaled = PoseSolver()(2.5 * p.points2d, p.template, p.visibility)
    torch.testing.assert_close(scaled.scale, 2.5 * base.scale)
    torch.testing.assert_close(scaled.rotation, base.rotation)
    Q = rotations_at([1.0], generator=torch.Generator().manual_seed(0))[0]
    rotated = PoseSolver()(p.points2d, p.template @ Q.T, p.visibility)
    torch.testing.assert_close(rotated.rotation, base.rotation @ Q.T)
    torch.testing.assert_close(rotated.cost, base.cost)


def test_batched_equals_looped(dtype):
    p = small_problem(dtype, batch=5, noise=0.05)
    sol = PoseSolver()(p.points2d, p.template, p.visibility)
    tol = {"atol": 1e-10, "rtol": 1e-8} if dtype == F64 else {"atol": 1e-4, "rtol": 1e-4}
    for b in range(5):
        alone = PoseSolver()(p.points2d[b : b + 1], p.template, p.visibility[b : b + 1])
        for name in ("rotation", "translation", "scale", "projected", "cost", "converged"):
            torch.testing.assert_close(getattr(sol, name)[b : b + 1], getattr(alone, name), **tol)


def test_batched_points3d_equal_unbatched(tol):
    p = small_problem(batch=3)
    a = PoseSolver()(p.points2d, p.template, p.visibility)
    b = PoseSolver()(p.points2d, p.template.expand(3, *p.template.shape), p.visibility)
    for x, y in zip(solution_tensors(a), solution_tensors(b), strict=True):
        torch.testing.assert_close(x, y, **tol)


def test_weights_none_equals_ones(tol):
    p = small_problem(batch=3, weighted=False)
    a = PoseSolver()(p.points2d, p.template)
    b = PoseSolver()(p.points2d, p.template, torch.ones(3, 12, dtype=F64))
    for x, y in zip(solution_tensors(a), solution_tensors(b), strict=True):
        torch.testing.assert_close(x, y, **tol)


# ----------------------------------------------------------------------------------------------
# gradients
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scale", ["joint", "std"])
@pytest.mark.parametrize("batched_points", [False, True], ids=["points3d(N,3)", "points3d(B,N,3)"])
def test_gradcheck_whole_solve(scale, batched_points):
    """float64 gradcheck of every output w.r.t. points2d, points3d and weights, on a noisy
    problem (non-zero residuals) at a converged solution."""
    p = small_problem(batch=2, n=10, noise=0.05, seed=21)
    X = p.template.expand(2, *p.template.shape).clone() if batched_points else p.template
    inputs = [x.clone().requires_grad_() for x in (p.points2d, X, p.visibility)]
    solver = PoseSolver(scale=scale)
    assert solver(*inputs).converged.all()

    def fn(u, X, w):
        sol = solver(u, X, w)
        assert sol.converged.all()
        return solution_tensors(sol)

    assert gradcheck(fn, inputs)


# ----------------------------------------------------------------------------------------------
# theseus backend
# ----------------------------------------------------------------------------------------------


@pytest.mark.filterwarnings(THESEUS_NUMPY_WARNING)
@pytest.mark.parametrize("scale", ["joint", "std"])
def test_theseus_matches_native(theseus_backend, scale, dtype):
    p = small_problem(dtype, batch=4, n=15, noise=0.02, seed=8)
    native = PoseSolver(scale=scale)(p.points2d, p.template, p.visibility)
    # With the paper's fixed scale the residuals are large and Theseus' Gauss-Newton converges
    # only linearly: more iterations, and only samples it reports converged are compared.
    iters = 400 if scale == "std" else 100
    other = PoseSolver(scale=scale, backend=theseus_backend, max_iters=iters)(
        p.points2d, p.template, p.visibility
    )
    ok = other.converged
    assert native.converged.all()
    assert ok.all() if scale == "joint" else ok.sum() >= 1
    for x in solution_tensors(other):
        assert x.dtype == dtype
    atol = 1e-6 if dtype == F64 else 1e-3
    assert geodesic_distance(other.rotation.double(), native.rotation.double())[ok].max() < atol
    torch.testing.assert_close(other.translation[ok], native.translation[ok], atol=atol, rtol=0)
    torch.testing.assert_close(other.scale[ok], native.scale[ok], atol=atol, rtol=0)
    torch.testing.assert_close(other.cost[ok], native.cost[ok], atol=atol, rtol=1e-5)


@pytest.mark.filterwarnings(THESEUS_NUMPY_WARNING)
def test_theseus_robustness_noise_free(theseus_backend):
    g = torch.Generator().manual_seed(9)
    p = rigid_problem(100, icosphere_template(), generator=g)
    sol = PoseSolver(backend=theseus_backend)(p.points2d, p.template)
    assert sol.converged.all()
    assert geodesic_distance(sol.rotation, p.rotation).max() < 1e-6


@pytest.mark.filterwarnings(THESEUS_NUMPY_WARNING)
def test_theseus_gradients_match_native_on_noise_free_data(theseus_backend):
    """On zero-residual data the Gauss-Newton Hessian of theseus' implicit backward is the exact
    one, so its gradients agree with the native backward."""
    g = torch.Generator().manual_seed(10)
    p = rigid_problem(3, random_points(12, generator=g), generator=g)
    weights = 0.3 + 0.7 * torch.rand(3, 12, generator=g, dtype=F64)
    grads = {}
    for backend in ("native", theseus_backend):
        inputs = [x.clone().requires_grad_() for x in (p.points2d, p.template, weights)]
        sol = PoseSolver(backend=backend)(*inputs)
        assert sol.converged.all()
        loss = sum(
            (x * torch.cos(torch.arange(x.numel()).reshape(x.shape))).sum()
            for x in solution_tensors(sol)[:3]
        )
        grads[backend] = torch.autograd.grad(loss, inputs)
    for a, b in zip(grads["native"], grads[theseus_backend], strict=True):
        torch.testing.assert_close(b, a, atol=1e-6, rtol=1e-4)


# ----------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------


@pytest.fixture
def pose_inputs():
    return small_problem(batch=2, n=12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"scale": "fixed"}, r"scale: expected one of 'joint', 'std', got 'fixed'"),
        ({"backend": "ceres"}, r"backend: expected one of 'native', 'theseus', got 'ceres'"),
        (
            {"init": "zero"},
            r"init: expected one of 'closed_form', 'random', 'identity', got 'zero'",
        ),
        ({"max_iters": 0}, r"max_iters: expected a positive int, got 0"),
        ({"max_iters": 2.5}, r"max_iters: expected a positive int, got 2.5"),
    ],
)
def test_error_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PoseSolver(**kwargs)


@pytest.mark.parametrize(
    ("which", "make", "match"),
    [
        (
            0,
            lambda p: p.points2d[..., :1],
            r"points2d: expected shape \(B, N, 2\), got \(2, 12, 1\)",
        ),
        (0, lambda p: p.points2d[0], r"points2d: expected shape \(B, N, 2\), got \(12, 2\)"),
        (
            1,
            lambda p: p.template[:, :2],
            r"template: expected shape \(N, 3\) or \(B, N, 3\) with B=2, N=12, got \(12, 2\)",
        ),
        (
            1,
            lambda p: p.template[:7],
            r"template: expected shape \(N, 3\) or \(B, N, 3\) with B=2, N=12, got \(7, 3\)",
        ),
        (
            1,
            lambda p: p.template.expand(5, 12, 3),
            r"template: expected shape \(N, 3\) or \(B, N, 3\) with B=2, N=12, got \(5, 12, 3\)",
        ),
        (
            2,
            lambda p: p.visibility[:, :3],
            r"visibility: expected shape \(B, N\) with B=2, N=12, got \(2, 3\)",
        ),
        (2, lambda p: p.visibility[:1], r"visibility: expected shape \(B, N\) with B=2, N=12"),
    ],
)
def test_error_shapes(pose_inputs, which, make, match):
    args = [pose_inputs.points2d, pose_inputs.template, pose_inputs.visibility]
    args[which] = make(pose_inputs)
    with pytest.raises(ShapeError, match=match):
        PoseSolver()(*args)


@pytest.mark.parametrize(
    ("which", "make", "error", "match"),
    [
        (0, lambda x: x.tolist(), TypeError, r"points2d: expected a torch.Tensor, got list"),
        (1, lambda x: x.numpy(), TypeError, r"template: expected a torch.Tensor, got ndarray"),
        (0, lambda x: x.long(), TypeError, r"points2d: expected a floating-point tensor"),
        (1, lambda x: x.long(), TypeError, r"template: expected a floating-point tensor"),
        (
            0,
            lambda x: x.index_fill(1, torch.tensor([0]), float("nan")),
            ValueError,
            r"points2d: expected finite values",
        ),
        (
            1,
            lambda x: x.index_fill(0, torch.tensor([0]), float("inf")),
            ValueError,
            r"template: expected finite values",
        ),
        (
            2,
            lambda x: x.index_fill(1, torch.tensor([0]), float("nan")),
            ValueError,
            r"visibility: expected finite values",
        ),
        (2, lambda x: x - 1.0, ValueError, r"visibility: expected values in \[0, 1\]"),
        (2, lambda x: x + 1.0, ValueError, r"visibility: expected values in \[0, 1\]"),
    ],
)
def test_error_types_and_values(pose_inputs, which, make, error, match):
    args = [pose_inputs.points2d, pose_inputs.template, pose_inputs.visibility]
    args[which] = make(args[which])
    with pytest.raises(error, match=match):
        PoseSolver()(*args)


def test_check_values_false_skips_value_checks(pose_inputs):
    """``check_values=False`` reads no values: weights outside [0, 1] are then the caller's
    business (the solve still runs)."""
    p = pose_inputs
    sol = PoseSolver(check_values=False)(p.points2d, p.template, 2.0 * p.visibility)
    assert torch.isfinite(sol.rotation).all()


def test_random_camera_builder_covers_upside_down_views():
    """Sanity check of the builder the robustness tests rely on: about half the views are upside
    down (the object's y axis pointing up in the image)."""
    p = rigid_problem(
        2000,
        random_points(4, generator=torch.Generator().manual_seed(0)),
        generator=torch.Generator().manual_seed(1),
    )
    upside_down = (p.rotation[:, 1, 1] < 0).double().mean()
    assert 0.45 < upside_down < 0.55
    assert np.all(p.scale.numpy() > 0)
