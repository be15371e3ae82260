"""Differentiable pose and deformation solvers (imports only ``ttp.geometry``).

- :class:`PoseDeformSolver`: the camera and deformation coefficients of TTP's per-image
  optimisation layer, jointly (default) or by the paper's alternation.
- :class:`PoseSolver`: the rigid weak-perspective pose from 2D-3D correspondences.
- :class:`RidgeDeformSolver`: the closed-form coefficients for a fixed camera.

The implicit-function backward they share lives in ``ttp.solvers.implicit``.

Example:
    >>> import torch
    >>> from ttp.solvers import PoseDeformSolver
    >>> solver = PoseDeformSolver(n_iters=4, gamma=1e-2)
    >>> out = solver(torch.rand(2, 50, 2), torch.randn(50, 3), torch.randn(3, 50, 3))
    >>> out.rotation.shape, out.coefficients.shape, out.converged.shape
    (torch.Size([2, 3, 3]), torch.Size([2, 3]), torch.Size([2]))
"""

from .pose import PoseSolution, PoseSolver
from .pose_deform import PoseDeformOutput, PoseDeformSolver
from .ridge import RidgeDeformSolver

__all__ = [
    "PoseDeformOutput",
    "PoseDeformSolver",
    "PoseSolution",
    "PoseSolver",
    "RidgeDeformSolver",
]
