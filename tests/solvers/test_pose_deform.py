"""Tests for ``ttp.solvers.PoseDeformSolver``: the pose-and-deformation layer (docs/solvers.rst).

References: ``scipy.optimize.least_squares`` on the same objective from 20 random starts
(``solver_references.scipy_multistart``); the paper's alternation written out here with
``PoseSolver`` and ``RidgeDeformSolver``; the ground truth of noise-free views of an
identifiable basis; finite differences (``gradcheck``) through the whole solve.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from solver_builders import (
    DEGENERATE_CASES,
    deform_problem,
    degenerate_problem,
    icosphere_template,
    identifiable_basis,
    random_points,
    small_deform_problem,
)
from solver_references import objective_torch, scipy_multistart
from torch.autograd import gradcheck

from ttp.geometry import ShapeError, WeakPerspectiveCamera, geodesic_distance
from ttp.solvers import PoseDeformSolver, PoseSolver, RidgeDeformSolver, SolverOutput

F64 = torch.float64
DEG = math.pi / 180
#: the fields of the output's public contract, in order
DESIGN_FIELDS = (
    "rotation",
    "translation",
    "scale",
    "coefficients",
    "vertices",
    "projected",
    "cost",
    "converged",
)
FLOAT_FIELDS = DESIGN_FIELDS[:-1]
#: every field of SolverOutput (iterations can differ between batched and looped solves)
OUTPUT_FIELDS = (*DESIGN_FIELDS, "iterations")
THESEUS_NUMPY_WARNING = "ignore:__array__ implementation doesn't accept a copy:DeprecationWarning"


def small(dtype=F64, *, batch=3, n=12, k=2, noise=0.02, seed=0):
    return small_deform_problem(
        batch, n, k, generator=torch.Generator().manual_seed(seed), dtype=dtype, noise=noise
    )


def float_outputs(out: SolverOutput) -> tuple[torch.Tensor, ...]:
    return tuple(getattr(out, name) for name in FLOAT_FIELDS)


def assert_in_so3(R: torch.Tensor, atol: float) -> None:
    eye = torch.eye(3, dtype=R.dtype, device=R.device).expand_as(R)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, atol=atol, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones_like(R[:, 0, 0]), atol=atol, rtol=0)


def paper_loop(u, T, basis, v, *, gamma, n_iters, scale="joint"):
    """The paper's alternation written out: from c = 0, ``n_iters`` rounds of a rigid pose
    solve on the current shape, then the ridge solve for c with that camera."""
    c = u.new_zeros(u.shape[0], basis.shape[-3])
    for _ in range(n_iters):
        shape = T + torch.einsum("knd,bk->bnd", basis, c)
        pose = PoseSolver(scale=scale)(u, shape, v)
        c = RidgeDeformSolver(gamma=gamma)(u, T, basis, pose.camera, v).coefficients
    return pose, c


# ----------------------------------------------------------------------------------------------
# output contract
# ----------------------------------------------------------------------------------------------


def test_output_fields_are_the_design_contract():
    assert tuple(f.name for f in dataclasses.fields(SolverOutput)) == OUTPUT_FIELDS
    assert dataclasses.is_dataclass(SolverOutput)
    out = PoseDeformSolver()(*small().inputs())
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.cost = out.cost
    assert isinstance(out.camera, WeakPerspectiveCamera)


@pytest.mark.parametrize("basis_kind", ["none", "shared", "batched"])
def test_shapes_dtype_device(dtype, device, basis_kind):
    p = small(dtype, batch=3, n=12, k=2).to(dtype, device)
    basis = {
        "none": None,
        "shared": p.basis,
        "batched": None if p.basis is None else p.basis.expand(3, *p.basis.shape),
    }[basis_kind]
    out = PoseDeformSolver()(p.points2d, p.template, basis, p.visibility)
    k = 0 if basis_kind == "none" else 2
    shapes = {
        "rotation": (3, 3, 3),
        "translation": (3, 2),
        "scale": (3,),
        "coefficients": (3, k),
        "vertices": (3, 12, 3),
        "projected": (3, 12, 2),
        "cost": (3,),
        "converged": (3,),
    }
    for name, shape in shapes.items():
        x = getattr(out, name)
        assert x.shape == shape, name
        assert x.device == device, name
        assert x.dtype == (torch.bool if name == "converged" else dtype), name
    assert out.converged.all()


@pytest.mark.parametrize(
    ("method", "scale"), [("joint", "joint"), ("joint", "std"), ("alternate", "joint")]
)
def test_outputs_are_consistent(dtype, tol, method, scale):
    """rotation in SO(3), scale > 0, vertices = template + basis @ c, projected = the camera
    projection of the vertices, cost = l evaluated independently."""
    p = small(dtype, batch=4)
    gamma = 0.05
    out = PoseDeformSolver(gamma=gamma, method=method, scale=scale)(*p.inputs())
    assert out.converged.all()
    assert_in_so3(out.rotation, atol=1e-5 if dtype == torch.float32 else 1e-12)
    assert (out.scale > 0).all()
    vertices = p.template + torch.einsum("knd,bk->bnd", p.basis, out.coefficients)
    torch.testing.assert_close(out.vertices, vertices, **tol)
    torch.testing.assert_close(out.projected, out.camera.project(vertices), **tol)
    cost = objective_torch(
        out.rotation,
        out.translation,
        out.scale,
        out.coefficients,
        p.points2d,
        p.template,
        p.basis,
        p.visibility,
        gamma,
    )
    torch.testing.assert_close(out.cost, cost, **tol)


def test_rigid_equals_pose_solver(tol):
    """basis None (K = 0): the coefficients are empty, the vertices are the template and the
    camera is PoseSolver's."""
    p = small(batch=3)
    out = PoseDeformSolver()(p.points2d, p.template, None, p.visibility)
    pose = PoseSolver()(p.points2d, p.template, p.visibility)
    assert out.coefficients.shape == (3, 0)
    torch.testing.assert_close(out.vertices, p.template.expand(3, 12, 3))
    for name in ("rotation", "translation", "scale", "projected", "cost", "converged"):
        torch.testing.assert_close(getattr(out, name), getattr(pose, name), **tol)
    empty = PoseDeformSolver()(p.points2d, p.template, p.basis[:0], p.visibility)
    for name in FLOAT_FIELDS:
        torch.testing.assert_close(getattr(empty, name), getattr(out, name), **tol)


def test_is_a_module_without_parameters():
    gamma = torch.tensor(0.1, requires_grad=True)
    solver = PoseDeformSolver(gamma=gamma)
    assert isinstance(solver, torch.nn.Module)
    assert list(solver.parameters()) == []


# ----------------------------------------------------------------------------------------------
# against references
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("scale", "noise", "k", "gamma"),
    [
        ("joint", 0.02, 2, 0.01),
        ("joint", 0.1, 2, 0.01),
        ("joint", 0.1, 3, 0.0),
        ("std", 0.02, 2, 0.01),
        ("std", 0.1, 3, 0.0),
    ],
)
def test_cost_not_above_scipy_multistart(scale, noise, k, gamma):
    """The joint solve's cost is at most the best of 20 scipy least-squares runs from random
    starts (N = 10, noisy, random visibilities), to a relative 1e-9."""
    p = small(batch=2, n=10, k=k, noise=noise, seed=31)
    out = PoseDeformSolver(gamma=gamma, scale=scale)(*p.inputs())
    assert out.converged.all()
    for b in range(2):
        ref = scipy_multistart(
            p.points2d[b], p.template, p.basis, p.visibility[b], gamma, scale_mode=scale, seed=b
        )
        assert out.cost[b].item() <= ref.cost * (1 + 1e-9) + 1e-14, (b, sorted(ref.costs)[:3])
        if noise == 0.02:
            angle = geodesic_distance(out.rotation[b], torch.as_tensor(ref.rotation))
            assert angle < 1e-5
            torch.testing.assert_close(
                out.coefficients[b], torch.as_tensor(ref.coefficients), atol=1e-5, rtol=0
            )


@pytest.mark.slow
@pytest.mark.parametrize("scale", ["joint", "std"])
@pytest.mark.parametrize("noise", [0.01, 0.05, 0.15])
def test_cost_not_above_scipy_multistart_sweep(scale, noise):
    """The same on more samples and sizes (slow)."""
    for seed, (n, k, gamma) in enumerate(((8, 1, 0.0), (12, 3, 0.01), (15, 4, 0.1))):
        p = small(batch=4, n=n, k=k, noise=noise, seed=100 + seed)
        out = PoseDeformSolver(gamma=gamma, scale=scale)(*p.inputs())
        for b in range(4):
            ref = scipy_multistart(
                p.points2d[b], p.template, p.basis, p.visibility[b], gamma, scale_mode=scale
            )
            assert out.cost[b].item() <= ref.cost * (1 + 1e-9) + 1e-14, (n, k, b)


def test_alternate_reproduces_the_paper_loop(tol):
    """method="alternate" with n_iters rounds is the loop PoseSolver -> RidgeDeformSolver from
    c = 0, in values and in gradients."""
    p = small(batch=3, noise=0.05)
    for n_iters in (1, 4):
        leaves = [x.clone().requires_grad_() for x in p.inputs()]
        out = PoseDeformSolver(n_iters=n_iters, gamma=0.05, method="alternate")(*leaves)
        weights = [
            torch.cos(torch.arange(x.numel(), dtype=F64)).reshape(x.shape)
            for x in float_outputs(out)[:4]
        ]
        grads = torch.autograd.grad(
            sum((w * x).sum() for w, x in zip(weights, float_outputs(out), strict=False)), leaves
        )
        ref_leaves = [x.clone().requires_grad_() for x in p.inputs()]
        pose, c = paper_loop(*ref_leaves, gamma=0.05, n_iters=n_iters)
        for name, ref in (
            ("rotation", pose.rotation),
            ("translation", pose.translation),
            ("scale", pose.scale),
            ("coefficients", c),
            ("converged", pose.converged),
        ):
            torch.testing.assert_close(getattr(out, name), ref, **tol)
        ref_grads = torch.autograd.grad(
            sum(
                (w * x).sum()
                for w, x in zip(
                    weights, (pose.rotation, pose.translation, pose.scale, c), strict=True
                )
            ),
            ref_leaves,
        )
        for a, b in zip(grads, ref_grads, strict=True):
            torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8)


def test_alternate_rounds_start_at_the_previous_pose(monkeypatch):
    """Rounds 2+ of the alternation start from the previous round's pose, not from the
    closed form: the same solution as the paper's loop, whose every round starts anew, and
    no more iterations in all. (On a trained model's regressed points, 200 test images of the
    quick reproduction, it halved them: 2459 against 4685.)"""
    import ttp.solvers.pose_deform as pose_deform

    starts, outputs = [], []

    def spy(data, options, initial=None):
        starts.append(initial)
        outputs.append(solve(data, options, initial))
        return outputs[-1]

    solve = pose_deform.solve
    monkeypatch.setattr(pose_deform, "solve", spy)
    p = small(batch=3, noise=0.05)
    u, T, basis, v = p.inputs()
    out = PoseDeformSolver(n_iters=4, gamma=0.05, method="alternate")(u, T, basis, v)
    assert starts[0] is None and len(starts) == 4
    for previous, start in zip(outputs[:-1], starts[1:], strict=True):
        torch.testing.assert_close(start.rotation, previous.rotation.detach())
        torch.testing.assert_close(start.log_scale, previous.scale.detach().log())
    c, cold = u.new_zeros(u.shape[0], basis.shape[-3]), 0
    for _ in range(4):
        pose = PoseSolver()(u, T + torch.einsum("knd,bk->bnd", basis, c), v)
        c = RidgeDeformSolver(gamma=0.05)(u, T, basis, pose.camera, v).coefficients
        cold = cold + pose.iterations
    torch.testing.assert_close(out.coefficients, c, atol=1e-8, rtol=1e-6)
    assert out.iterations.sum() <= cold.sum(), (out.iterations, cold)


def test_alternate_std_reproduces_the_paper_loop(tol):
    p = small(batch=3, noise=0.05)
    out = PoseDeformSolver(n_iters=3, gamma=0.05, method="alternate", scale="std")(*p.inputs())
    pose, c = paper_loop(*p.inputs(), gamma=0.05, n_iters=3, scale="std")
    torch.testing.assert_close(out.rotation, pose.rotation, **tol)
    torch.testing.assert_close(out.scale, pose.scale, **tol)
    torch.testing.assert_close(out.coefficients, c, **tol)


def test_joint_cost_not_above_alternate():
    """The joint solve reaches the joint minimum; the alternation need not."""
    p = small(batch=6, noise=0.05, k=3, seed=4)
    joint = PoseDeformSolver(gamma=0.01)(*p.inputs())
    for n_iters in (1, 4, 10):
        alt = PoseDeformSolver(gamma=0.01, method="alternate", n_iters=n_iters)(*p.inputs())
        assert (joint.cost <= alt.cost * (1 + 1e-9)).all()


def test_per_sample_gamma_shrinks_coefficients():
    p = small(batch=1, noise=0.02)
    u, T, B, v = p.inputs()
    gammas = torch.tensor([0.0, 0.1, 1.0, 10.0, 1e4], dtype=F64)
    out = PoseDeformSolver(gamma=gammas)(u.expand(5, -1, -1), T, B, v.expand(5, -1))
    norms = out.coefficients.norm(dim=-1)
    assert (norms[1:] < norms[:-1]).all()
    for i, gamma in enumerate(gammas.tolist()):
        alone = PoseDeformSolver(gamma=gamma)(u, T, B, v)
        torch.testing.assert_close(out.coefficients[i : i + 1], alone.coefficients)


# ----------------------------------------------------------------------------------------------
# robustness
# ----------------------------------------------------------------------------------------------


def identifiable_problem(batch, *, seed, k=5, **kwargs):
    g = torch.Generator().manual_seed(seed)
    T = icosphere_template()
    basis = identifiable_basis(T, k, generator=g)
    return deform_problem(batch, T, basis, generator=g, **kwargs)


def test_robustness_identifiable_basis_noise_free(record_property):
    """200 uniformly random views (upside down included) of the 642-vertex template deformed by
    5 identifiable modes, gamma = 0: pose and shape recovered for at least 99% of them."""
    p = identifiable_problem(200, seed=0)
    out = PoseDeformSolver(gamma=0.0)(*p.inputs())
    angle = geodesic_distance(out.rotation, p.rotation)
    shape = (out.coefficients - p.coefficients).abs().amax(-1)
    ok = (angle < 1e-8) & (shape < 1e-8) & ((out.scale - p.scale).abs() < 1e-8)
    record_property("deform_noise_free_recovered", float(ok.double().mean()))
    record_property("deform_noise_free_max_rotation_error_rad", float(angle.max()))
    assert ok.double().mean() >= 0.99
    assert out.converged.double().mean() >= 0.99


def test_robustness_identifiable_basis_float32(record_property):
    p = identifiable_problem(100, seed=1, dtype=torch.float32)
    out = PoseDeformSolver(gamma=0.0)(*p.inputs())
    angle = geodesic_distance(out.rotation.double(), p.rotation.double())
    shape = (out.coefficients - p.coefficients).abs().amax(-1)
    ok = (angle < 1e-4) & (shape < 1e-4)
    record_property("deform_noise_free_float32_recovered", float(ok.double().mean()))
    assert ok.double().mean() >= 0.99


@pytest.mark.parametrize("method", ["joint", "alternate"])
def test_robustness_outliers(method, record_property):
    """30% of the points replaced by uniform garbage with zero visibility, noise 0.01 on the
    rest: at least 99% of 200 views within 2 degrees."""
    p = identifiable_problem(200, seed=2, noise=0.01, outliers=0.3)
    out = PoseDeformSolver(gamma=1e-3, method=method)(*p.inputs())
    angle = geodesic_distance(out.rotation, p.rotation)
    within = float((angle < 2 * DEG).double().mean())
    record_property(f"deform_outliers_{method}_within_2deg", within)
    assert within >= 0.99


def test_std_scale_is_biased_on_exact_data(record_property):
    """Record (no strong claim): the paper's fixed scale on exact deformed views."""
    p = identifiable_problem(50, seed=3)
    joint = PoseDeformSolver(gamma=0.0)(*p.inputs())
    std = PoseDeformSolver(gamma=0.0, scale="std")(*p.inputs())
    angle = geodesic_distance(std.rotation, p.rotation) / DEG
    record_property("deform_std_rotation_error_deg_median", float(angle.median()))
    assert torch.isfinite(std.cost).all()
    assert (joint.cost <= std.cost + 1e-12).all()


# ----------------------------------------------------------------------------------------------
# degenerate input
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", DEGENERATE_CASES)
@pytest.mark.parametrize(
    ("method", "scale", "dtype"),
    [
        ("joint", "joint", F64),
        ("joint", "std", F64),
        ("alternate", "joint", F64),
        ("joint", "joint", torch.float32),
    ],
    ids=["joint-f64", "std-f64", "alternate-f64", "joint-f32"],
)
def test_degenerate_input(case, method, scale, dtype):
    """A degenerate sample next to a good one: no NaN/Inf in any output nor in the gradient of
    the sum of all outputs w.r.t. points2d, template, basis and visibility; converged is False
    for it, and the good sample stays converged with the solution it has alone."""
    p, degenerate = degenerate_problem(
        generator=torch.Generator().manual_seed(5), dtype=dtype, cases=(case,)
    )
    leaves = [x.clone().requires_grad_() for x in p.inputs()]
    solver = PoseDeformSolver(gamma=0.01, method=method, scale=scale)
    out = solver(*leaves)
    for name in FLOAT_FIELDS:
        assert torch.isfinite(getattr(out, name)).all(), name
    sum(x.sum() for x in float_outputs(out)).backward()
    for name, x in zip(("points2d", "template", "basis", "visibility"), leaves, strict=True):
        assert torch.isfinite(x.grad).all(), f"gradient of {name}"
    assert out.converged.tolist() == (~degenerate).tolist()
    alone = solver(*(x[:1] for x in p.inputs()))
    tol = {"atol": 1e-10, "rtol": 1e-8} if dtype == F64 else {"atol": 1e-4, "rtol": 1e-4}
    for name in FLOAT_FIELDS:
        torch.testing.assert_close(getattr(out, name)[:1], getattr(alone, name), **tol)


def test_degenerate_all_cases_in_one_batch():
    p, degenerate = degenerate_problem(generator=torch.Generator().manual_seed(6))
    leaves = [x.clone().requires_grad_() for x in p.inputs()]
    out = PoseDeformSolver(gamma=0.01)(*leaves)
    assert all(torch.isfinite(x).all() for x in float_outputs(out))
    sum(x.sum() for x in float_outputs(out)).backward()
    assert all(torch.isfinite(x.grad).all() for x in leaves)
    assert bool(out.converged[0])
    # every degenerate sample but the coincident 2D points, which test_degenerate_input covers
    others = degenerate & torch.tensor(
        [c != "coincident_points2d" for c in ("", *DEGENERATE_CASES)]
    )
    assert not out.converged[others].any()


def test_invisible_mode_without_ridge_is_not_converged():
    """A mode that moves only invisible points, gamma = 0: its coefficient is undetermined, so
    the sample is not converged; outputs and gradients stay finite."""
    p = small(batch=2, n=12, k=2)
    basis = p.basis.expand(2, *p.basis.shape).clone()
    basis[1, 1, :6] = 0.0
    v = p.visibility.clone()
    v[1, 6:] = 0.0
    leaves = [x.clone().requires_grad_() for x in (p.points2d, p.template, basis, v)]
    out = PoseDeformSolver(gamma=0.0)(*leaves)
    assert out.converged.tolist() == [True, False]
    sum(x.sum() for x in float_outputs(out)).backward()
    assert all(torch.isfinite(x.grad).all() for x in leaves)


# ----------------------------------------------------------------------------------------------
# batching
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["joint", "alternate"])
def test_batched_equals_looped(dtype, method):
    p = small(dtype, batch=4, noise=0.05)
    solver = PoseDeformSolver(gamma=0.05, method=method)
    out = solver(*p.inputs())
    tol = {"atol": 1e-10, "rtol": 1e-8} if dtype == F64 else {"atol": 1e-4, "rtol": 1e-4}
    for b in range(4):
        alone = solver(p.points2d[b : b + 1], p.template, p.basis, p.visibility[b : b + 1])
        for name in DESIGN_FIELDS:
            torch.testing.assert_close(getattr(out, name)[b : b + 1], getattr(alone, name), **tol)


def test_batched_template_and_basis_equal_shared(tol):
    p = small(batch=3)
    a = PoseDeformSolver()(*p.inputs())
    b = PoseDeformSolver()(
        p.points2d,
        p.template.expand(3, *p.template.shape),
        p.basis.expand(3, *p.basis.shape),
        p.visibility,
    )
    for name in FLOAT_FIELDS:
        torch.testing.assert_close(getattr(a, name), getattr(b, name), **tol)


def test_visibility_none_equals_ones(tol):
    p = small(batch=3)
    a = PoseDeformSolver()(p.points2d, p.template, p.basis)
    b = PoseDeformSolver()(p.points2d, p.template, p.basis, torch.ones(3, 12, dtype=F64))
    for name in FLOAT_FIELDS:
        torch.testing.assert_close(getattr(a, name), getattr(b, name), **tol)


def test_random_init_is_reproducible():
    p = small(batch=3)
    runs = [
        PoseDeformSolver(init="random", generator=torch.Generator().manual_seed(0))(*p.inputs())
        for _ in range(2)
    ]
    for name in DESIGN_FIELDS:
        torch.testing.assert_close(getattr(runs[0], name), getattr(runs[1], name), rtol=0, atol=0)


# ----------------------------------------------------------------------------------------------
# gradients
# ----------------------------------------------------------------------------------------------


def gradcheck_solve(
    solver_kwargs, *, fields=FLOAT_FIELDS, fast_mode=False, seed=41, n=10, k=2, gamma_shape=()
):
    """gradcheck of the outputs ``fields`` w.r.t. points2d, template, basis, visibility and a
    tensor gamma, on a noisy problem (non-zero residuals) at a converged solution."""
    p = small(batch=2, n=n, k=k, noise=0.05, seed=seed)
    gamma = torch.full(gamma_shape, 0.05, dtype=F64)
    inputs = [x.clone().requires_grad_() for x in (*p.inputs(), gamma)]

    def fn(u, T, B, v, gamma):
        out = PoseDeformSolver(gamma=gamma, **solver_kwargs)(u, T, B, v)
        assert out.converged.all()
        return tuple(getattr(out, name) for name in fields)

    assert gradcheck(fn, inputs, fast_mode=fast_mode)


#: the solved quantities and the cost (vertices and projected are checked in fast mode: they
#: are plain differentiable functions of these, and their many entries make full mode slow)
SOLVED_FIELDS = ("rotation", "translation", "scale", "coefficients", "cost")


@pytest.mark.parametrize("scale", ["joint", "std"])
def test_gradcheck_joint(scale):
    gradcheck_solve({"method": "joint", "scale": scale}, fields=SOLVED_FIELDS)


@pytest.mark.parametrize("scale", ["joint", "std"])
def test_gradcheck_joint_all_outputs_fast(scale):
    gradcheck_solve({"method": "joint", "scale": scale}, fast_mode=True, seed=43)


def test_gradcheck_joint_per_sample_gamma():
    gradcheck_solve({"method": "joint"}, gamma_shape=(2,), seed=42, fast_mode=True)


@pytest.mark.parametrize("scale", ["joint", "std"])
def test_gradcheck_alternate_fast(scale):
    """Fast-mode gradcheck (random projections) of the unrolled alternation."""
    gradcheck_solve({"method": "alternate", "scale": scale, "n_iters": 2}, fast_mode=True)


@pytest.mark.parametrize("scale", ["joint", pytest.param("std", marks=pytest.mark.slow)])
def test_gradcheck_alternate_full(scale):
    gradcheck_solve(
        {"method": "alternate", "scale": scale, "n_iters": 2}, fields=SOLVED_FIELDS, n=8
    )


def test_gradients_reach_every_input():
    p = small(batch=2)
    gamma = torch.tensor(0.05, dtype=F64, requires_grad=True)
    leaves = [x.clone().requires_grad_() for x in p.inputs()]
    out = PoseDeformSolver(gamma=gamma)(*leaves)
    for name in FLOAT_FIELDS:
        x = getattr(out, name)
        weights = torch.cos(torch.arange(x.numel(), dtype=F64)).reshape(x.shape)
        grads = torch.autograd.grad(
            (weights * x).sum(), [*leaves, gamma], retain_graph=True, allow_unused=True
        )
        assert grads[0] is not None and grads[0].abs().sum() > 0, name
        assert all(g is None or torch.isfinite(g).all() for g in grads), name


# ----------------------------------------------------------------------------------------------
# theseus backend
# ----------------------------------------------------------------------------------------------


@pytest.mark.filterwarnings(THESEUS_NUMPY_WARNING)
@pytest.mark.parametrize(
    ("method", "scale", "k"),
    [("joint", "joint", 2), ("joint", "std", 2), ("joint", "joint", 0), ("alternate", "joint", 2)],
)
def test_theseus_matches_native(theseus_backend, dtype, method, scale, k):
    """The same solution as the native backend, in both dtypes, dtype preserved."""
    p = small(dtype, batch=4, n=15, k=max(k, 1), noise=0.02, seed=7)
    basis = p.basis if k else None
    args = (p.points2d, p.template, basis, p.visibility)
    native = PoseDeformSolver(gamma=0.01, method=method, scale=scale)(*args)
    # The paper's fixed scale leaves large residuals, where Theseus' Gauss-Newton converges
    # only linearly: it gets more iterations, and only the samples it reports converged are
    # compared (its converged flag must be honest, and most must converge).
    iters = 400 if scale == "std" else 100
    other = PoseDeformSolver(
        gamma=0.01, method=method, scale=scale, backend=theseus_backend, max_iters=iters
    )(*args)
    assert native.converged.all()
    ok = other.converged
    # In float32 Theseus' linear convergence on the std problem reaches the rounding floor
    # before stationarity; then its converged flag must say so, which is all that is checked.
    if scale == "joint":
        assert ok.all()
    elif dtype == F64:
        assert ok.sum() >= 1
    for name in FLOAT_FIELDS:
        assert getattr(other, name).dtype == dtype, name
    atol = 1e-6 if dtype == F64 else 1e-3
    angle = geodesic_distance(other.rotation.double(), native.rotation.double())
    assert (angle[ok] < atol).all()
    for name in ("translation", "scale", "coefficients", "vertices", "projected"):
        torch.testing.assert_close(
            getattr(other, name)[ok], getattr(native, name)[ok], atol=atol, rtol=0
        )
    torch.testing.assert_close(other.cost[ok], native.cost[ok], atol=atol, rtol=1e-5)


@pytest.mark.filterwarnings(THESEUS_NUMPY_WARNING)
def test_theseus_gradients_match_native_on_noise_free_data(theseus_backend):
    """Zero residuals and gamma = 0: theseus' Gauss-Newton implicit backward is then exact, so
    its gradients agree with the native (exact-Hessian) backward."""
    g = torch.Generator().manual_seed(8)
    T = random_points(15, generator=g)
    basis = 0.2 * torch.randn(2, 15, 3, generator=g, dtype=F64)
    p = deform_problem(3, T, basis, generator=g, coefficient_std=0.5)
    v = 0.3 + 0.7 * torch.rand(3, 15, generator=g, dtype=F64)
    grads = {}
    for backend in ("native", theseus_backend):
        leaves = [x.clone().requires_grad_() for x in (p.points2d, p.template, p.basis, v)]
        out = PoseDeformSolver(gamma=0.0, backend=backend)(*leaves)
        assert out.converged.all()
        loss = sum(
            (torch.cos(torch.arange(x.numel(), dtype=F64)).reshape(x.shape) * x).sum()
            for x in (out.rotation, out.translation, out.scale, out.coefficients)
        )
        grads[backend] = torch.autograd.grad(loss, leaves)
    for a, b in zip(grads["native"], grads[theseus_backend], strict=True):
        torch.testing.assert_close(b, a, atol=1e-6, rtol=1e-4)


@pytest.mark.filterwarnings(THESEUS_NUMPY_WARNING)
def test_theseus_degenerate_input(theseus_backend):
    p, degenerate = degenerate_problem(
        generator=torch.Generator().manual_seed(9),
        cases=tuple(c for c in DEGENERATE_CASES if c != "coincident_points2d"),
    )
    leaves = [x.clone().requires_grad_() for x in p.inputs()]
    out = PoseDeformSolver(gamma=0.01, backend=theseus_backend)(*leaves)
    assert all(torch.isfinite(x).all() for x in float_outputs(out))
    sum(x.sum() for x in float_outputs(out)).backward()
    assert all(torch.isfinite(x.grad).all() for x in leaves)
    assert out.converged.tolist() == (~degenerate).tolist()


@pytest.mark.filterwarnings(THESEUS_NUMPY_WARNING)
def test_theseus_robustness_identifiable_basis(theseus_backend):
    p = identifiable_problem(50, seed=10, k=3)
    out = PoseDeformSolver(gamma=0.0, backend=theseus_backend)(*p.inputs())
    angle = geodesic_distance(out.rotation, p.rotation)
    shape = (out.coefficients - p.coefficients).abs().amax(-1)
    assert ((angle < 1e-6) & (shape < 1e-6)).double().mean() >= 0.99


# ----------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"method": "lm"}, r"method: expected one of 'joint', 'alternate', got 'lm'"),
        ({"scale": "fixed"}, r"scale: expected one of 'joint', 'std', got 'fixed'"),
        ({"backend": "ceres"}, r"backend: expected one of 'native', 'theseus', got 'ceres'"),
        (
            {"init": "zero"},
            r"init: expected one of 'closed_form', 'random', 'identity', got 'zero'",
        ),
        ({"n_iters": 0, "method": "alternate"}, r"n_iters: expected a positive int, got 0"),
        ({"n_iters": True, "method": "alternate"}, r"n_iters: expected a positive int"),
        ({"n_iters": 4}, r'n_iters: only the "alternate" method has rounds'),
        ({"max_iters": 0}, r"max_iters: expected a positive int, got 0"),
        ({"max_iters": 3.0}, r"max_iters: expected a positive int, got 3.0"),
    ],
)
def test_error_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PoseDeformSolver(**kwargs)


@pytest.mark.parametrize(
    "make",
    [
        lambda: PoseDeformSolver(1e-2),
        lambda: PoseSolver("std"),
        lambda: RidgeDeformSolver(1e-2),
    ],
    ids=["PoseDeformSolver", "PoseSolver", "RidgeDeformSolver"],
)
def test_options_are_keyword_only(make):
    """``PoseDeformSolver(1e-2)`` meant gamma and used to fail on n_iters; now Python names it."""
    with pytest.raises(TypeError, match="positional argument"):
        make()


@pytest.mark.parametrize("method", ["joint", "alternate"])
def test_iterations_reported(method):
    """Iterations per sample: at least one LM step each, summed over the rounds when
    alternating; a solve limited to 2 steps per pose solve reports no more than that."""
    p = small(batch=3)
    rounds = {"n_iters": 3} if method == "alternate" else {}
    out = PoseDeformSolver(method=method, **rounds)(*p.inputs())
    assert out.iterations.dtype == torch.int64 and (out.iterations >= 1).all()
    capped = PoseDeformSolver(method=method, max_iters=2, **rounds)(*p.inputs())
    assert (capped.iterations <= 2 * rounds.get("n_iters", 1)).all()


@pytest.fixture
def inputs():
    return small(batch=2, n=12, k=2)


ARGS = ("points2d", "template", "basis", "visibility")


@pytest.mark.parametrize(
    ("name", "make", "match"),
    [
        (
            "points2d",
            lambda x: x[..., :1],
            r"points2d: expected shape \(B, N, 2\), got \(2, 12, 1\)",
        ),
        ("points2d", lambda x: x[0], r"points2d: expected shape \(B, N, 2\), got \(12, 2\)"),
        (
            "points2d",
            lambda x: x[None],
            r"points2d: expected shape \(B, N, 2\), got \(1, 2, 12, 2\)",
        ),
        (
            "template",
            lambda x: x[:11],
            r"template: expected shape \(N, 3\) or \(B, N, 3\) with B=2, N=12, got \(11, 3\)",
        ),
        (
            "template",
            lambda x: x[None, None],
            r"template: expected shape \(N, 3\) or \(B, N, 3\) with B=2, N=12, got \(1, 1, 12, 3\)",
        ),
        (
            "template",
            lambda x: x.expand(3, 12, 3),
            r"template: expected shape \(N, 3\) or \(B, N, 3\) with B=2, N=12, got \(3, 12, 3\)",
        ),
        (
            "basis",
            lambda x: x[:, :11],
            r"basis: expected shape \(K, N, 3\) or \(B, K, N, 3\) with B=2, N=12, got \(2, 11, 3\)",
        ),
        (
            "basis",
            lambda x: x[..., :2],
            r"basis: expected shape \(K, N, 3\) or \(B, K, N, 3\) with B=2, N=12, got \(2, 12, 2\)",
        ),
        (
            "basis",
            lambda x: x.expand(3, *x.shape),
            r"basis: expected shape \(K, N, 3\) or \(B, K, N, 3\) with B=2, N=12, "
            r"got \(3, 2, 12, 3\)",
        ),
        (
            "visibility",
            lambda x: x[:, :11],
            r"visibility: expected shape \(B, N\) with B=2, N=12, got \(2, 11\)",
        ),
        (
            "visibility",
            lambda x: x[:1],
            r"visibility: expected shape \(B, N\) with B=2, N=12, got \(1, 12\)",
        ),
    ],
)
def test_error_shapes(inputs, name, make, match):
    args = dict(zip(ARGS, inputs.inputs(), strict=True))
    args[name] = make(args[name])
    with pytest.raises(ShapeError, match=match):
        PoseDeformSolver()(**args)


def _nan_at_first(x: torch.Tensor) -> torch.Tensor:
    y = x.clone()
    y.view(-1)[0] = float("nan")
    return y


@pytest.mark.parametrize(
    ("name", "make", "error", "match"),
    [
        (
            "points2d",
            lambda x: x.tolist(),
            TypeError,
            r"points2d: expected a torch.Tensor, got list",
        ),
        ("template", lambda x: x.numpy(), TypeError, r"template: expected a torch.Tensor"),
        ("points2d", lambda x: x.long(), TypeError, r"points2d: expected a floating-point tensor"),
        ("visibility", lambda x: x.long(), TypeError, r"visibility: expected a floating-point"),
        ("basis", lambda x: x.int(), TypeError, r"basis: expected a floating-point"),
        (
            "points2d",
            _nan_at_first,
            ValueError,
            r"points2d: expected finite values, got NaN or Inf",
        ),
        ("template", lambda x: x * float("inf"), ValueError, r"template: expected finite values"),
        ("basis", _nan_at_first, ValueError, r"basis: expected finite values"),
        ("visibility", _nan_at_first, ValueError, r"visibility: expected finite values"),
        ("visibility", lambda x: x - 1.0, ValueError, r"visibility: expected values in \[0, 1\]"),
        ("visibility", lambda x: x + 1.0, ValueError, r"visibility: expected values in \[0, 1\]"),
    ],
)
def test_error_types_and_values(inputs, name, make, error, match):
    args = dict(zip(ARGS, inputs.inputs(), strict=True))
    args[name] = make(args[name])
    with pytest.raises(error, match=match):
        PoseDeformSolver()(**args)


@pytest.mark.parametrize(
    ("gamma", "error", "match"),
    [
        (-1.0, ValueError, r"gamma: expected a (finite )?non-negative ridge weight, got -1.0"),
        (
            float("nan"),
            ValueError,
            r"gamma: expected a (finite )?non-negative ridge weight, got nan",
        ),
        (float("inf"), ValueError, r"gamma"),
        ("0.1", TypeError, r"gamma"),
        (
            torch.tensor(-1.0, dtype=F64),
            ValueError,
            r"gamma: expected a (finite )?non-negative ridge weight",
        ),
        (torch.tensor(float("inf"), dtype=F64), ValueError, r"gamma: expected finite values"),
        (
            torch.ones(3, dtype=F64),
            ShapeError,
            r"gamma: expected a float, a 0-d tensor or shape \(2,\), got \(3,\)",
        ),
        (
            torch.ones(2, 1, dtype=F64),
            ShapeError,
            r"gamma: expected a float, a 0-d tensor or shape \(2,\), got \(2, 1\)",
        ),
        (torch.tensor(1), TypeError, r"gamma: expected a floating-point tensor"),
    ],
    ids=[
        "negative",
        "nan",
        "inf",
        "str",
        "negative-tensor",
        "inf-tensor",
        "wrong-length",
        "2d",
        "int-tensor",
    ],
)
def test_error_gamma(inputs, gamma, error, match):
    with pytest.raises(error, match=match):
        PoseDeformSolver(gamma=gamma)(*inputs.inputs())


# ----------------------------------------------------------------------------------------------
# warm start
# ----------------------------------------------------------------------------------------------


def test_warm_start_reaches_the_same_minimum_in_fewer_iterations():
    """From a previous solve of slightly moved inputs (an outer optimisation's step), the
    solve reaches the minimum of the cold start, with its gradients, in fewer iterations; from
    its own solution it stops at once."""
    p = small(batch=6, noise=0.02, k=3, seed=5)
    u, T, basis, v = p.inputs()
    solver = PoseDeformSolver(gamma=0.01)
    previous = solver(u, T, basis, v)
    moved = basis + 0.02 * torch.randn(basis.shape, generator=torch.Generator().manual_seed(1),
                                       dtype=F64)  # fmt: skip
    moved.requires_grad_(True)
    cold = solver(u, T, moved, v)
    warm = solver(u, T, moved, v, initial=previous)
    assert bool(cold.converged.all()) and bool(warm.converged.all())
    torch.testing.assert_close(warm.cost, cold.cost, rtol=1e-9, atol=1e-14)
    torch.testing.assert_close(warm.coefficients, cold.coefficients, rtol=1e-6, atol=1e-8)
    assert int(warm.iterations.sum()) < int(cold.iterations.sum())
    (g_cold,) = torch.autograd.grad(cold.cost.sum(), moved)
    (g_warm,) = torch.autograd.grad(warm.cost.sum(), moved)
    torch.testing.assert_close(g_warm, g_cold, rtol=1e-6, atol=1e-9)
    again = solver(u, T, moved.detach(), v, initial=warm)
    assert int(again.iterations.max()) <= 1


def test_warm_start_bad_input():
    p = small(batch=3, k=2)
    u, T, basis, v = p.inputs()
    out = PoseDeformSolver(gamma=0.01)(u, T, basis, v)
    with pytest.raises(TypeError, match="initial: expected a SolverOutput"):
        PoseDeformSolver()(u, T, basis, v, initial=(out.rotation, out.translation))
    with pytest.raises(ShapeError, match=r"initial\.rotation"):
        PoseDeformSolver()(u[:2], T, basis, v[:2], initial=out)
    with pytest.raises(ShapeError, match=r"initial\.coefficients"):
        PoseDeformSolver()(u, T, basis[:1], v, initial=out)
    with pytest.raises(ValueError, match='initial: a warm start needs method="joint"'):
        PoseDeformSolver(method="alternate")(u, T, basis, v, initial=out)
    bad = dataclasses.replace(out, scale=out.scale * float("nan"))
    with pytest.raises(ValueError, match="initial: expected finite"):
        PoseDeformSolver()(u, T, basis, v, initial=bad)
