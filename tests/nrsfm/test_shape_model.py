"""Tests for ``ttp.nrsfm``: rigid factorisation, the shape model and its fit.

References: the ground truth of noise-free synthetic views (a rigid shape, and a low-rank
deforming shape whose modes have no camera-gauge part) under random weak-perspective cameras;
the benchmark's e3D (``ttp.metrics.nrsfm_error``) for the recovered shapes.
"""

from __future__ import annotations

import math

import pytest
import torch

from ttp.geometry import ShapeError, WeakPerspectiveCamera, random_rotation
from ttp.metrics import nrsfm_error
from ttp.nrsfm import (
    DeformableShapeModel,
    FitHistory,
    RigidFactorization,
    camera_frame_shapes,
    fit_shape_model,
    object_frame_shapes,
    rigid_factorization,
)
from ttp.solvers import PoseDeformSolver, SolverOutput

F64 = torch.float64


def _cameras(frames: int, generator: torch.Generator, dtype: torch.dtype = F64):
    """Random rotations, translations in [-0.2, 0.2] and scales in [0.5, 1.5]."""
    rotation = random_rotation(frames, generator=generator, dtype=F64)
    translation = 0.4 * torch.rand(frames, 2, generator=generator, dtype=F64) - 0.2
    scale = 0.5 + torch.rand(frames, generator=generator, dtype=F64)
    return WeakPerspectiveCamera(rotation.to(dtype), translation.to(dtype), scale.to(dtype))


def _rigid_problem(frames: int = 12, points: int = 15, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    shape = torch.randn(points, 3, generator=g, dtype=F64) * torch.tensor([1.0, 0.7, 0.4])
    camera = _cameras(frames, g)
    return camera.project(shape.expand(frames, points, 3)), shape, camera


def _deforming_problem(frames: int = 40, points: int = 18, modes: int = 2, seed: int = 0):
    """Views of ``T + B c`` with a gauge-free, unit-RMS basis (what the model can represent)."""
    g = torch.Generator().manual_seed(seed)
    truth = DeformableShapeModel(
        torch.randn(points, 3, generator=g, dtype=F64) * torch.tensor([1.0, 0.7, 0.4]),
        torch.randn(modes, points, 3, generator=g, dtype=F64),
    )
    template = truth.normalized_template().detach()
    basis = truth.normalized_basis().detach()
    coefficients = 0.25 * torch.randn(frames, modes, generator=g, dtype=F64)
    shapes = template + torch.einsum("knd,fk->fnd", basis, coefficients)
    camera = _cameras(frames, g)
    return camera.project(shapes), shapes


def _procrustes_error(estimate: torch.Tensor, truth: torch.Tensor) -> float:
    """Relative RMS error of (P, 3) ``estimate`` after the best similarity (reflection allowed)."""
    x = estimate - estimate.mean(0)
    y = truth - truth.mean(0)
    u, s, vh = torch.linalg.svd(x.T @ y)
    scale = s.sum() / (x * x).sum()
    return float((scale * x @ (u @ vh) - y).norm() / y.norm())


# ---------------------------------------------------------------------------------------------
# rigid_factorization


def test_rigid_factorization_exact_on_rigid_data() -> None:
    points2d, shape, camera = _rigid_problem()
    fit = rigid_factorization(points2d)
    assert isinstance(fit, RigidFactorization)
    assert fit.template.shape == (15, 3) and fit.rotation.shape == (12, 3, 3)
    assert fit.translation.shape == (12, 2) and fit.scale.shape == (12,) and fit.cost.shape == (12,)
    assert _procrustes_error(fit.template, shape) < 1e-10
    eye = torch.eye(3, dtype=F64)
    assert torch.allclose(fit.rotation @ fit.rotation.transpose(1, 2), eye.expand(12, 3, 3))
    assert torch.allclose(torch.linalg.det(fit.rotation), torch.ones(12, dtype=F64))
    projected = WeakPerspectiveCamera(fit.rotation, fit.translation, fit.scale).project(
        fit.template.expand(12, 15, 3)
    )
    assert torch.allclose(projected, points2d, atol=1e-10)
    assert float(fit.cost.max()) < 1e-20
    # the template is normalised and the scales carry the units of the points
    assert torch.allclose(fit.template.mean(0), torch.zeros(3, dtype=F64), atol=1e-12)
    assert math.isclose(float(fit.template.square().sum(-1).mean()), 1.0, rel_tol=1e-12)
    relative = fit.scale / camera.scale
    assert torch.allclose(relative, relative[0].expand(12), rtol=1e-9)


def test_rigid_factorization_float32() -> None:
    points2d, shape, _ = _rigid_problem()
    fit = rigid_factorization(points2d.float())
    assert fit.template.dtype == torch.float32 and fit.rotation.dtype == torch.float32
    assert _procrustes_error(fit.template.double(), shape) < 1e-4


def test_rigid_factorization_missing_data_ignores_masked_entries() -> None:
    points2d, shape, _ = _rigid_problem(frames=16, points=15)
    g = torch.Generator().manual_seed(1)
    visibility = (torch.rand(16, 15, generator=g) > 0.2).to(F64)
    garbage = points2d.clone()
    garbage[visibility == 0] = float("nan")
    fit = rigid_factorization(garbage, visibility)
    assert _procrustes_error(fit.template, shape) < 1e-6
    assert bool(torch.isfinite(fit.rotation).all()) and float(fit.cost.max()) < 1e-10
    other = points2d.clone()
    other[visibility == 0] = 1e6
    again = rigid_factorization(other, visibility)
    assert torch.equal(fit.template, again.template)


def test_rigid_factorization_higher_rank_cameras_on_deforming_data() -> None:
    """Rank 3K cameras (the first corrective triplet) fit a deforming sequence's rigid part."""
    points2d, _ = _deforming_problem(frames=30, points=12, modes=1)
    fit = rigid_factorization(points2d, rank=6)
    assert bool(torch.isfinite(fit.template).all()) and fit.rotation.shape == (30, 3, 3)
    eye = torch.eye(3, dtype=F64).expand(30, 3, 3)
    assert torch.allclose(fit.rotation @ fit.rotation.transpose(1, 2), eye, atol=1e-12)


def test_metric_upgrade_jacobian_matches_autograd() -> None:
    from ttp.nrsfm.factorization import _metric_residuals

    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(7, 6, generator=g, dtype=F64), torch.randn(7, 6, generator=g, dtype=F64)
    Q = torch.randn(6, 3, generator=g, dtype=F64)
    _, analytic = _metric_residuals(Q, a, b, jacobian=True)
    numeric = torch.autograd.functional.jacobian(
        lambda q: _metric_residuals(q.reshape(6, 3), a, b)[0], Q.reshape(-1)
    )
    assert torch.allclose(analytic, numeric, atol=1e-12)


@pytest.mark.parametrize(
    ("args", "kwargs", "error", "match"),
    [
        ((torch.zeros(5, 10, 3, dtype=F64),), {}, ShapeError, "points2d"),
        ((torch.zeros(5, 10, 2, dtype=F64), torch.ones(5, 9, dtype=F64)), {}, ShapeError, "visib"),
        ((torch.zeros(5, 10, 2, dtype=F64), torch.ones(5, 10).long()), {}, TypeError, "visib"),
        ((torch.zeros(5, 10, 2, dtype=torch.int64),), {}, TypeError, "points2d"),
        (([[0.0, 1.0]],), {}, TypeError, "points2d"),
        ((torch.zeros(5, 10, 2, dtype=F64),), {"rank": 2}, ValueError, "rank"),
        ((torch.zeros(5, 10, 2, dtype=F64),), {"rank": 10}, ValueError, "rank"),
        ((torch.zeros(1, 10, 2, dtype=F64),), {}, ValueError, "rank"),
        ((torch.zeros(5, 10, 2, dtype=F64),), {"restarts": 0}, ValueError, "restarts"),
        ((torch.full((5, 10, 2), float("nan"), dtype=F64),), {}, ValueError, "points2d"),
        (
            (torch.zeros(5, 10, 2, dtype=F64), torch.full((5, 10), 2.0, dtype=F64)),
            {},
            ValueError,
            r"\[0, 1\]",
        ),
    ],
)
def test_rigid_factorization_bad_inputs(args, kwargs, error, match) -> None:
    with pytest.raises(error, match=match):
        rigid_factorization(*args, **kwargs)


# ---------------------------------------------------------------------------------------------
# DeformableShapeModel


def test_model_normalises_template_and_basis() -> None:
    g = torch.Generator().manual_seed(0)
    model = DeformableShapeModel(
        5.0 + 3.0 * torch.randn(20, 3, generator=g, dtype=F64),
        torch.randn(3, 20, 3, generator=g, dtype=F64),
    )
    assert model.num_points == 20 and model.num_modes == 3
    T, B = model.normalized_template().detach(), model.normalized_basis().detach()
    assert torch.allclose(T.mean(0), torch.zeros(3, dtype=F64), atol=1e-12)
    assert math.isclose(float(T.square().sum(-1).mean()), 1.0, rel_tol=1e-12)
    assert torch.allclose(B.mean(1), torch.zeros(3, 3, dtype=F64), atol=1e-12)
    assert torch.allclose(B.square().sum(-1).mean(-1), torch.ones(3, dtype=F64))
    # no component along the first-order camera gauge: scaling and rotating the template
    axes = torch.eye(3, dtype=F64)
    gauge = [T] + [torch.linalg.cross(axes[a].expand(20, 3), T, dim=-1) for a in range(3)]
    for direction in gauge:
        assert float((B * direction).sum((-1, -2)).abs().max()) < 1e-10
    free = DeformableShapeModel(model.template, model.basis, gauge_fix=False)
    assert float((free.normalized_basis().detach() * T).sum((-1, -2)).abs().max()) > 1e-3


def test_model_solve_and_gradients() -> None:
    points2d, _ = _deforming_problem(frames=6, points=12, modes=2)
    g = torch.Generator().manual_seed(3)
    model = DeformableShapeModel(
        torch.randn(12, 3, generator=g, dtype=F64), torch.randn(2, 12, 3, generator=g, dtype=F64)
    )
    out = model.solve(points2d)
    assert isinstance(out, SolverOutput)
    assert out.rotation.shape == (6, 3, 3) and out.coefficients.shape == (6, 2)
    out.cost.sum().backward()
    for p in (model.template, model.basis):
        assert p.grad is not None and bool(torch.isfinite(p.grad).all())
        assert float(p.grad.abs().max()) > 0
    assert torch.equal(model(points2d).cost, out.cost.detach())


def test_model_rigid_and_add_modes() -> None:
    points2d, shape, _ = _rigid_problem()
    model = DeformableShapeModel(shape)
    with torch.no_grad():
        out = model.solve(points2d)
    assert out.coefficients.shape == (12, 0) and float(out.cost.max()) < 1e-20
    model.add_modes(torch.randn(2, 15, 3, dtype=F64))
    assert model.num_modes == 2 and isinstance(model.basis, torch.nn.Parameter)
    with pytest.raises(ShapeError, match="modes"):
        model.add_modes(torch.randn(2, 14, 3, dtype=F64))


def test_model_float32() -> None:
    model = DeformableShapeModel(torch.randn(10, 3), torch.randn(1, 10, 3))
    out = model.solve(torch.rand(3, 10, 2))
    assert out.rotation.dtype == torch.float32 and out.coefficients.dtype == torch.float32


@pytest.mark.parametrize(
    ("args", "error", "match"),
    [
        ((torch.zeros(10, 2),), ShapeError, "template"),
        ((torch.zeros(3, 3),), ShapeError, "template"),
        ((torch.zeros(10, 3), torch.zeros(2, 9, 3)), ShapeError, "basis"),
        ((torch.zeros(10, 3), torch.zeros(2, 10, 3, dtype=F64)), TypeError, "basis"),
        ((torch.zeros(10, 3), None, "solver"), TypeError, "solver"),
        ((torch.zeros(10, 3, dtype=torch.int64),), TypeError, "template"),
    ],
)
def test_model_bad_inputs(args, error, match) -> None:
    with pytest.raises(error, match=match):
        DeformableShapeModel(*args)


# ---------------------------------------------------------------------------------------------
# object_frame_shapes, camera_frame_shapes


def test_reconstruction_helpers() -> None:
    points2d, shape, camera = _rigid_problem()
    out = PoseDeformSolver()(points2d, shape + 2.0)
    shapes = object_frame_shapes(out)
    assert shapes.shape == (12, 15, 3)
    expected = camera.scale[:, None, None] * (shape - shape.mean(0))
    assert torch.allclose(shapes, expected, atol=1e-9)
    cam = camera_frame_shapes(out)
    assert torch.equal(cam[..., :2], out.projected)
    assert torch.allclose(cam[..., :2], points2d, atol=1e-10)
    assert torch.allclose(cam[..., 2], out.camera.depth(out.vertices))
    with pytest.raises(TypeError, match="output"):
        object_frame_shapes(shapes)
    with pytest.raises(TypeError, match="output"):
        camera_frame_shapes(shapes)


# ---------------------------------------------------------------------------------------------
# fit_shape_model


def test_fit_recovers_low_rank_shapes() -> None:
    points2d, shapes = _deforming_problem(frames=24, points=12, modes=2)
    model, history = fit_shape_model(points2d, num_modes=2, iterations=30, gamma=0.0)
    assert isinstance(history, FitHistory) and model.num_modes == 2
    # (an L-BFGS line search may finish a few evaluations past a stage's budget)
    assert len(history.loss) == len(history.num_modes) == len(history.seconds) < 40
    assert history.num_modes[0] == 1 and history.num_modes[-1] == 2
    assert history.loss[0] > 1e-3 and history.loss[-1] < 1e-5
    with torch.no_grad():
        out = model.solve(points2d)
    assert bool(out.converged.all())
    truth = shapes * _cameras_scale(points2d, shapes)[:, None, None]
    assert float(nrsfm_error(object_frame_shapes(out), truth)) < 1e-2  # flat depth: ~0.5


def _cameras_scale(points2d: torch.Tensor, shapes: torch.Tensor) -> torch.Tensor:
    """(F,) the per-frame scale of the views (the ratio of image spread to projected spread is
    not it, so re-solve the exact camera)."""
    return PoseDeformSolver()(points2d, shapes).scale


def test_fit_respects_visibility() -> None:
    """Entries with visibility 0 never matter: garbage there gives the identical fit."""
    points2d, shapes = _deforming_problem(frames=20, points=12, modes=1, seed=2)
    g = torch.Generator().manual_seed(4)
    visibility = (torch.rand(20, 12, generator=g) > 0.15).to(F64)
    corrupted = points2d.clone()
    corrupted[visibility == 0] = float("nan")
    model, history = fit_shape_model(corrupted, visibility, num_modes=1, iterations=15, gamma=0.0)
    other = points2d.clone()
    other[visibility == 0] = -1e3
    model2, history2 = fit_shape_model(other, visibility, num_modes=1, iterations=15, gamma=0.0)
    # equal to rounding (BLAS kernels may sum in an order that depends on memory alignment)
    assert torch.allclose(torch.tensor(history.loss), torch.tensor(history2.loss), rtol=1e-9)
    assert torch.allclose(model.template, model2.template, rtol=1e-8, atol=1e-10)
    assert history.loss[-1] < 1e-4 * history.loss[0]
    with torch.no_grad():
        out = model.solve(torch.where(visibility[..., None] > 0, corrupted, 0.0), visibility)
    truth = shapes * _cameras_scale(points2d, shapes)[:, None, None]
    assert float(nrsfm_error(object_frame_shapes(out), truth)) < 1e-2


def test_fit_is_deterministic() -> None:
    points2d, _ = _deforming_problem(frames=20, points=12, modes=1, seed=5)
    runs = []
    for _ in range(2):
        g = torch.Generator().manual_seed(7)
        runs.append(fit_shape_model(points2d, num_modes=1, iterations=8, generator=g))
    (m1, h1), (m2, h2) = runs
    assert h1.loss == h2.loss
    assert torch.equal(m1.template, m2.template) and torch.equal(m1.basis, m2.basis)


def test_fit_from_fixed_camera_factorization() -> None:
    """init="factorization": exact rank-9 views give exact cameras, and alternating least
    squares with them fixed recovers the shapes before any gradient step."""
    points2d, shapes = _deforming_problem(frames=24, points=12, modes=2, seed=8)
    model, history = fit_shape_model(
        points2d,
        num_modes=2,
        iterations=3,
        gamma=0.0,
        rank=9,  # template and two modes: rank 3 (K + 1)
        init="factorization",
        camera_prior=1.0,
    )
    assert model.num_modes == 2 and not model.gauge_fix
    assert set(history.num_modes) == {2} and history.loss[0] < 1e-8
    with torch.no_grad():
        out = model.solve(points2d)
    truth = shapes * _cameras_scale(points2d, shapes)[:, None, None]
    assert float(nrsfm_error(object_frame_shapes(out), truth)) < 1e-4


def test_fit_camera_prior_adds_the_rotation_term() -> None:
    points2d, _ = _deforming_problem(frames=16, points=10, modes=1, seed=9)
    _, plain = fit_shape_model(points2d, num_modes=1, iterations=1, schedule="joint")
    _, tied = fit_shape_model(
        points2d, num_modes=1, iterations=1, schedule="joint", camera_prior=10.0
    )
    assert tied.loss[0] >= plain.loss[0]
    assert torch.equal(tied.rigid.rotation, plain.rigid.rotation)


@pytest.mark.parametrize(("schedule", "optimizer"), [("joint", "lbfgs"), ("incremental", "adam")])
def test_fit_schedules_and_optimizers(schedule: str, optimizer: str) -> None:
    points2d, _ = _deforming_problem(frames=20, points=12, modes=2, seed=6)
    model, history = fit_shape_model(
        points2d, num_modes=2, iterations=6, schedule=schedule, optimizer=optimizer, lr=1e-3
    )
    assert model.num_modes == 2 and len(history.loss) <= 6
    assert history.loss[-1] <= history.loss[0]
    assert history.gamma > 0 and model.solver.gamma == history.gamma


def test_fit_rigid_and_float32() -> None:
    points2d, shape, _ = _rigid_problem()
    model, history = fit_shape_model(points2d.float(), num_modes=0, iterations=3)
    assert model.num_modes == 0 and model.template.dtype == torch.float32
    assert history.loss[-1] < 1e-6
    assert _procrustes_error(model.normalized_template().detach().double(), shape) < 1e-3


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"num_modes": -1}, ValueError, "num_modes"),
        ({"iterations": 0}, ValueError, "iterations"),
        ({"gamma": -1.0}, ValueError, "gamma"),
        ({"gamma": float("nan")}, ValueError, "gamma"),
        ({"lr": 0.0}, ValueError, "lr"),
        ({"schedule": "greedy"}, ValueError, "'incremental', 'joint'"),
        ({"optimizer": "sgd"}, ValueError, "'lbfgs', 'adam'"),
        ({"init": "random"}, ValueError, "'rigid', 'factorization'"),
        ({"camera_prior": -1.0}, ValueError, "camera_prior"),
        ({"camera_prior": float("inf")}, ValueError, "camera_prior"),
        ({"rank": 30}, ValueError, "rank"),
        ({"max_solver_iters": 0}, ValueError, "max_solver_iters"),
        ({"visibility": torch.ones(12, 14, dtype=F64)}, ShapeError, "visibility"),
    ],
)
def test_fit_bad_inputs(kwargs, error, match) -> None:
    points2d, _, _ = _rigid_problem()
    with pytest.raises(error, match=match):
        fit_shape_model(points2d, **kwargs)
