r"""The rigid weak-perspective pose from 2D-3D correspondences: :class:`PoseSolver`."""

from __future__ import annotations

import torch
from torch import nn

from ttp.geometry import WeakPerspectiveCamera

from ._inputs import prepare
from ._solve import SolveOptions, solvable, solve
from .output import SolverOutput

__all__ = ["PoseSolver"]


class PoseSolver(nn.Module):
    r"""The weak-perspective camera that best explains 2D-3D correspondences.

    Minimises, per sample,

    .. math::
        \sum_i v_i \,\| u_i - (s\,(R T_i)_{xy} + t) \|^2

    over :math:`R \in SO(3)`, :math:`t \in \mathbb{R}^2`, :math:`s > 0`: a closed-form start
    (the weighted affine camera fit projected onto scaled rotations, exact on noise-free data)
    refined by Levenberg-Marquardt on :math:`SO(3) \times \mathbb{R}^2 \times \mathbb{R}_+` with
    analytic Jacobians and per-sample damping and stopping. The backward is implicit: one
    linear solve with the exact Hessian at the solution, so gradients reach ``points2d``,
    ``template`` and ``visibility``.

    Args:
        scale: ``"joint"`` solves translation and scale with the rotation; ``"std"`` fixes them
            to the weighted mean and pooled standard deviation of ``points2d``, as the TTP paper
            does (biased unless the template's projected spread matches).
        backend: ``"native"`` (batched torch) or ``"theseus"`` (theseus-ai's Levenberg-Marquardt
            with implicit backward, same objective and analytic Jacobians).
        init: ``"closed_form"``, ``"identity"``, or ``"random"`` (the original code's random
            rotation; pass ``generator`` for reproducibility).
        max_iters: the most LM iterations.
        tol: stop when the Newton decrement (the predicted decrease) falls below it relative
            to the cost (default ``10 eps`` of the dtype); Theseus' relative error tolerance
            with ``backend="theseus"``.
        check_values: also check the inputs are finite and visibilities in [0, 1] (reads values).
        generator: the random generator for ``init="random"``.

    Example:
        >>> from ttp.geometry import WeakPerspectiveCamera, random_rotation
        >>> g = torch.Generator().manual_seed(0)
        >>> X = torch.randn(2, 50, 3, generator=g, dtype=torch.float64)
        >>> R = random_rotation(2, generator=g, dtype=torch.float64)
        >>> cam = WeakPerspectiveCamera(R, torch.zeros(2, 2, dtype=torch.float64),
        ...                             torch.full((2,), 0.5, dtype=torch.float64))
        >>> sol = PoseSolver()(cam.project(X), X)
        >>> torch.allclose(sol.rotation, R), sol.converged.tolist()
        (True, [True, True])
    """

    def __init__(
        self,
        *,
        scale: str = "joint",
        backend: str = "native",
        init: str = "closed_form",
        max_iters: int = 100,
        tol: float | None = None,
        check_values: bool = True,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.options = SolveOptions(scale, backend, init, max_iters, tol, generator)
        self.check_values = check_values

    def forward(
        self,
        points2d: torch.Tensor,
        template: torch.Tensor,
        visibility: torch.Tensor | None = None,
    ) -> SolverOutput:
        """Solve.

        Args:
            points2d: (B, N, 2) image points, NDC. Its dtype is the solve's: the other
                inputs of another floating dtype are cast to it.
            template: (N, 3) or (B, N, 3) object-frame points.
            visibility: (B, N) weights in [0, 1] (bool: 0 or 1), or None for all ones.

        Returns:
            The :class:`~ttp.solvers.SolverOutput` (``coefficients`` (B, 0), ``vertices`` the
            template).
        """
        data = prepare(points2d, template, None, visibility, 0.0, check_values=self.check_values)
        data, valid = solvable(data)
        out = solve(data, self.options)
        camera = WeakPerspectiveCamera(out.rotation, out.translation, out.scale, check=False)
        points = data.deform(out.coefficients)
        projected = camera.project(points)
        cost = data.objective(projected, out.coefficients)
        return SolverOutput(
            out.rotation,
            out.translation,
            out.scale,
            out.coefficients,
            points,
            projected,
            cost,
            out.converged & valid,
            out.iterations,
        )
