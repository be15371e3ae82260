"""Solve from sparse keypoints, return the dense mesh: :func:`solve_from_keypoints`."""

from __future__ import annotations

import dataclasses

import torch

from ttp.geometry.validation import ShapeError, check_tensor

from .output import SolverOutput
from .pose import PoseSolver
from .pose_deform import PoseDeformSolver

__all__ = ["solve_from_keypoints"]


def solve_from_keypoints(
    solver: PoseDeformSolver | PoseSolver,
    points2d: torch.Tensor,
    template: torch.Tensor,
    keypoints: torch.Tensor,
    basis: torch.Tensor | None = None,
    visibility: torch.Tensor | None = None,
) -> SolverOutput:
    """Solve the camera (and coefficients) from P keypoints of a dense template, and return
    the dense deformed mesh.

    The keypoints are rows of a (P, N) matrix over the template's vertices (a vertex index
    per keypoint is the one-hot case): the solve sees the keypoints of the template and of
    each basis mode, and the coefficients it finds deform the whole mesh.

    Args:
        solver: a :class:`PoseDeformSolver` or (rigid, ``basis=None``) :class:`PoseSolver`.
        points2d: (B, P, 2) detected keypoints, NDC.
        template: (N, 3) or (B, N, 3) dense template.
        keypoints: (P,) int64 vertex indices, or a (P, N) float matrix
            (:func:`~ttp.geometry.keypoint_matrix`) whose rows average vertices.
        basis: (K, N, 3) or (B, K, N, 3) dense deformation basis, or None (rigid).
        visibility: (B, P) weights of the keypoints in [0, 1] (bool: 0 or 1), or None.

    Returns:
        The :class:`SolverOutput` with ``vertices`` (B, N, 3) and ``projected`` (B, N, 2) of
        the dense mesh; ``cost`` is the keypoints' objective.

    Raises:
        TypeError: ``solver`` is not one of the two solvers, or a basis with ``PoseSolver``.
        ShapeError: ``keypoints`` is not (P,) or (P, N) for the points and the template.

    Example:
        >>> from ttp.data import bird_template
        >>> from ttp.geometry import WeakPerspectiveCamera
        >>> bird = bird_template(subdivisions=2)
        >>> index = torch.tensor([0, 17, 40, 63, 90, 120, 150])
        >>> cam = WeakPerspectiveCamera.from_view(torch.tensor([30.0]), 20.0, scale=0.8)
        >>> out = solve_from_keypoints(PoseSolver(), cam.project(bird.verts[index]),
        ...                            bird.verts, index)
        >>> out.vertices.shape, bool(torch.allclose(out.projected, cam.project(bird.verts),
        ...                                         atol=1e-4))
        (torch.Size([1, 162, 3]), True)
    """
    if not isinstance(solver, (PoseDeformSolver, PoseSolver)):
        raise TypeError(
            f"solver: expected a PoseDeformSolver or PoseSolver, got {type(solver).__name__}"
        )
    if isinstance(solver, PoseSolver) and basis is not None:
        raise TypeError("basis: PoseSolver is rigid; use a PoseDeformSolver to solve a basis")
    sizes = check_tensor(points2d, "points2d", ("B", "P", 2))
    check_tensor(template, "template", (..., "N", 3))
    n = template.shape[-2]
    if not isinstance(keypoints, torch.Tensor):
        raise TypeError(f"keypoints: expected a torch.Tensor, got {type(keypoints).__name__}")
    if keypoints.is_floating_point():
        check_tensor(keypoints, "keypoints", ("P", n), sizes=sizes)
        matrix = keypoints.to(points2d.dtype)
    else:
        if keypoints.ndim != 1 or keypoints.shape[0] != sizes["P"]:
            raise ShapeError(
                f"keypoints: expected shape (P,) or (P, N) with P={sizes['P']}, N={n}, "
                f"got {tuple(keypoints.shape)}"
            )
        if keypoints.numel() and not (0 <= int(keypoints.min()) and int(keypoints.max()) < n):
            raise ValueError(f"keypoints: expected vertex indices in [0, {n}), got out of range")
        matrix = torch.nn.functional.one_hot(keypoints, n).to(points2d.dtype)
    template = template.to(points2d.dtype)
    sparse_template = matrix @ template
    if basis is None:  # both solvers take visibility by name
        sparse = solver(points2d, sparse_template, visibility=visibility)
    else:
        basis = basis.to(points2d.dtype)
        sparse = solver(points2d, sparse_template, matrix @ basis, visibility)
    vertices = template.expand(sizes["B"], n, 3)
    if basis is not None:
        equation = "knd,bk->bnd" if basis.ndim == 3 else "bknd,bk->bnd"
        vertices = vertices + torch.einsum(equation, basis, sparse.coefficients)
    return dataclasses.replace(sparse, vertices=vertices, projected=sparse.camera.project(vertices))
