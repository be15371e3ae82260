"""solve_from_keypoints: the camera and coefficients from P keypoints of a dense template
recover the dense ground-truth mesh on noise-free views; an index and its one-hot matrix give
the same solve; bad keypoints are named."""

from __future__ import annotations

import pytest
import torch

from ttp.data import bird_template
from ttp.geometry import ShapeError, WeakPerspectiveCamera, geodesic_distance, keypoint_matrix
from ttp.solvers import PoseDeformSolver, PoseSolver, RidgeDeformSolver, solve_from_keypoints

F64 = torch.float64


@pytest.fixture(scope="module")
def views():
    bird = bird_template(subdivisions=2, dtype=F64)
    g = torch.Generator().manual_seed(5)
    coefficients = 0.5 * torch.randn(4, bird.modes.shape[0], generator=g, dtype=F64)
    cam = WeakPerspectiveCamera.from_view(
        torch.tensor([-150.0, -40.0, 60.0, 170.0], dtype=F64), 25.0, scale=0.7
    )
    dense = bird.verts + torch.einsum("bk,knd->bnd", coefficients, bird.modes)
    index = torch.randperm(bird.verts.shape[0], generator=g)[:30]
    return bird, cam, coefficients, dense, index


def test_recovers_the_dense_mesh(views):
    bird, cam, coefficients, dense, index = views
    out = solve_from_keypoints(
        PoseDeformSolver(gamma=0.0), cam.project(dense[:, index]), bird.verts, index, bird.modes
    )
    assert out.converged.all()
    torch.testing.assert_close(out.coefficients, coefficients, atol=1e-8, rtol=0)
    torch.testing.assert_close(out.vertices, dense, atol=1e-8, rtol=0)
    torch.testing.assert_close(out.projected, cam.project(dense), atol=1e-8, rtol=0)
    assert (geodesic_distance(out.rotation, cam.rotation) < 1e-8).all()


def test_rigid_with_pose_solver_and_visibility(views):
    bird, cam, _, _, index = views
    visibility = torch.ones(4, 30, dtype=torch.bool)
    visibility[:, :5] = False
    points = cam.project(bird.verts[index].expand(4, -1, -1)).clone()
    points[:, :5] += 10.0  # hidden keypoints far off: ignored with their zero weight
    out = solve_from_keypoints(PoseSolver(), points, bird.verts, index, visibility=visibility)
    assert out.coefficients.shape == (4, 0)
    torch.testing.assert_close(out.projected, cam.project(bird.verts), atol=1e-8, rtol=0)


def test_index_and_matrix_agree(views):
    bird, cam, _, dense, index = views
    points = cam.project(dense[:, index])
    matrix = keypoint_matrix([[int(i)] for i in index], bird.verts.shape[0], dtype=F64)
    a = solve_from_keypoints(PoseDeformSolver(), points, bird.verts, index, bird.modes)
    b = solve_from_keypoints(PoseDeformSolver(), points, bird.verts, matrix, bird.modes)
    torch.testing.assert_close(a.vertices, b.vertices, atol=1e-10, rtol=0)


@pytest.mark.parametrize(
    ("solver", "keypoints", "basis", "error", "match"),
    [
        (RidgeDeformSolver(), "index", None, TypeError, r"solver: expected a PoseDeformSolver"),
        (PoseSolver(), "index", "modes", TypeError, r"basis: PoseSolver is rigid"),
        (PoseSolver(), "short", None, ShapeError, r"keypoints: expected shape \(P,\) or \(P, N\)"),
        (PoseSolver(), "out", None, ValueError, r"keypoints: expected vertex indices in"),
        (PoseSolver(), "list", None, TypeError, r"keypoints: expected a torch.Tensor"),
    ],
)
def test_errors(views, solver, keypoints, basis, error, match):
    bird, cam, _, dense, index = views
    keypoints = {
        "index": index,
        "short": index[:-1],
        "out": index + 1000,
        "list": index.tolist(),
    }[keypoints]
    basis = bird.modes if basis == "modes" else None
    with pytest.raises(error, match=match):
        solve_from_keypoints(solver, cam.project(dense[:, index]), bird.verts, keypoints, basis)
