"""The solvers on the real CUB bird template of TTP (../shared/data/templates/bird.obj)."""

from __future__ import annotations

import math

import torch
from solver_builders import deform_problem, identifiable_basis, rigid_problem

from ttp.geometry import geodesic_distance, load_mesh, normalize_verts
from ttp.solvers import PoseDeformSolver, PoseSolver


def _bird(shared_data) -> torch.Tensor:
    verts, _ = load_mesh(shared_data / "templates" / "bird.obj", dtype=torch.float64)
    return normalize_verts(verts)


def test_rigid_pose_on_the_bird_template(shared_data):
    """Every view of the 642-vertex bird, upside down included, exactly and with outliers."""
    T = _bird(shared_data)
    g = torch.Generator().manual_seed(21)
    exact = rigid_problem(300, T, generator=g)
    sol = PoseSolver()(exact.points2d, exact.template)
    assert sol.converged.all()
    assert geodesic_distance(sol.rotation, exact.rotation).max() < 1e-8
    noisy = rigid_problem(300, T, generator=g, noise=0.01, outliers=0.3)
    sol = PoseSolver()(noisy.points2d, noisy.template, noisy.visibility)
    within = geodesic_distance(sol.rotation, noisy.rotation) < math.radians(2)
    assert within.double().mean() >= 0.99


def test_joint_solve_on_the_bird_template(shared_data):
    T = _bird(shared_data)
    g = torch.Generator().manual_seed(22)
    basis = identifiable_basis(T, 16, generator=g)
    p = deform_problem(200, T, basis, generator=g)
    out = PoseDeformSolver(gamma=0.0)(p.points2d, p.template, p.basis)
    recovered = (geodesic_distance(out.rotation, p.rotation) < 1e-6) & (
        (out.coefficients - p.coefficients).abs().amax(-1) < 1e-6
    )
    assert recovered.double().mean() >= 0.99
    assert out.converged[recovered].all()
