"""Differentiable pose and deformation solvers (imports only ``ttp.geometry``).

- :class:`PoseDeformSolver`: the camera and deformation coefficients of TTP's per-image
  optimisation layer, jointly (default) or by the paper's alternation.
- :class:`PoseSolver`: the rigid weak-perspective pose from 2D-3D correspondences.
- :class:`RidgeDeformSolver`: the closed-form coefficients for a fixed camera.
- :func:`solve_from_keypoints`: any of the first two on P keypoints of a dense template,
  returning the dense mesh.

All three take the same inputs (``points2d``, ``template``, ``basis``, ``visibility``),
keyword-only options, and return a :class:`SolverOutput` with the same fields. The
implicit-function backward they share lives in ``ttp.solvers.implicit``.

Example:
    >>> import torch
    >>> from ttp.solvers import PoseDeformSolver
    >>> solver = PoseDeformSolver(gamma=1e-2)
    >>> out = solver(torch.rand(2, 50, 2), torch.randn(50, 3), torch.randn(3, 50, 3))
    >>> out.rotation.shape, out.coefficients.shape, out.converged.shape
    (torch.Size([2, 3, 3]), torch.Size([2, 3]), torch.Size([2]))
"""

from .keypoints import solve_from_keypoints
from .output import SolverOutput
from .pose import PoseSolver
from .pose_deform import PoseDeformSolver
from .ridge import RidgeDeformSolver

__all__ = [
    "PoseDeformSolver",
    "PoseSolver",
    "RidgeDeformSolver",
    "SolverOutput",
    "solve_from_keypoints",
]
