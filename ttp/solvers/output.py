"""The one result type of every solver: :class:`SolverOutput`."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ttp.geometry import WeakPerspectiveCamera

__all__ = ["SolverOutput"]


@dataclass(frozen=True)
class SolverOutput:
    """The result of :class:`~ttp.solvers.PoseSolver`, :class:`~ttp.solvers.PoseDeformSolver`
    and :class:`~ttp.solvers.RidgeDeformSolver`: the same fields whichever solved it.

    Attributes:
        rotation: (B, 3, 3) object-to-camera rotations, in SO(3).
        translation: (B, 2) translations, NDC.
        scale: (B,) scales (positive).
        coefficients: (B, K) deformation coefficients (K = 0 for a rigid solve).
        vertices: (B, N, 3) ``template + basis @ coefficients``, object frame.
        projected: (B, N, 2) weak-perspective projection of ``vertices``.
        cost: (B,) the value of the objective at the solution.
        converged: (B,) bool: the solve met its tolerance and the problem was well posed
            (see :doc:`/solvers`). It says the minimum was found, not that the points are
            explained: compare ``cost`` with the points' spread for that.
        iterations: (B,) int64 Levenberg-Marquardt iterations taken (summed over the rounds
            of the ``"alternate"`` method; 0 for the closed-form ridge solve).
    """

    rotation: torch.Tensor
    translation: torch.Tensor
    scale: torch.Tensor
    coefficients: torch.Tensor
    vertices: torch.Tensor
    projected: torch.Tensor
    cost: torch.Tensor
    converged: torch.Tensor
    iterations: torch.Tensor

    @property
    def camera(self) -> WeakPerspectiveCamera:
        """The solved cameras as a :class:`~ttp.geometry.WeakPerspectiveCamera`."""
        return WeakPerspectiveCamera(self.rotation, self.translation, self.scale, check=False)
