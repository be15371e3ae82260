r"""The closed-form deformation solve: :class:`RidgeDeformSolver`."""

from __future__ import annotations

import torch
from torch import nn

from ttp.geometry import WeakPerspectiveCamera

from ._inputs import prepare
from ._solve import ridge_coefficients, solvable
from .output import SolverOutput

__all__ = ["RidgeDeformSolver"]


class RidgeDeformSolver(nn.Module):
    r"""The deformation coefficients that best explain 2D points for a fixed camera.

    .. math::
        c^* = \arg\min_c \sum_i v_i \| u_i - (s\,(R (T_i + B_i c))_{xy} + t) \|^2
        + \gamma \|c\|^2

    is linear least squares with a ridge: its normal equations are solved by a batched
    Cholesky factorisation (never an explicit inverse), and autograd differentiates the solve
    with respect to every input, the camera included.

    Args:
        gamma: the ridge weight :math:`\gamma \ge 0` (a float, or a tensor to learn it).
        check_values: also check the inputs are finite (reads values).

    Example:
        >>> from ttp.geometry import WeakPerspectiveCamera
        >>> T, B = torch.randn(30, 3), torch.randn(2, 30, 3)
        >>> cam = WeakPerspectiveCamera(torch.eye(3)[None], torch.zeros(1, 2), torch.ones(1))
        >>> c = torch.tensor([[0.5, -1.0]])
        >>> u = cam.project((T + torch.einsum("knd,bk->bnd", B, c)))
        >>> RidgeDeformSolver(gamma=0.0)(u, T, B, cam).coefficients.round(decimals=4)
        tensor([[ 0.5000, -1.0000]])
    """

    def __init__(self, *, gamma: float | torch.Tensor = 1e-2, check_values: bool = True) -> None:
        super().__init__()
        self.gamma = gamma
        self.check_values = check_values

    def forward(
        self,
        points2d: torch.Tensor,
        template: torch.Tensor,
        basis: torch.Tensor,
        camera: WeakPerspectiveCamera,
        visibility: torch.Tensor | None = None,
    ) -> SolverOutput:
        """Solve.

        Args:
            points2d: (B, N, 2) image points, NDC. Its dtype is the solve's: the other
                inputs (and the camera) of another floating dtype are cast to it.
            template: (N, 3) or (B, N, 3) template vertices.
            basis: (K, N, 3) or (B, K, N, 3) deformation basis.
            camera: the B weak-perspective cameras.
            visibility: (B, N) weights in [0, 1] (bool: 0 or 1), or None for all ones.

        Returns:
            The :class:`~ttp.solvers.SolverOutput`: the given camera, the (B, K)
            ``coefficients``, ``iterations`` 0, and ``converged`` where the inputs are finite
            and not too large (see :doc:`/solvers`) and the coefficients finite.
        """
        if not isinstance(camera, WeakPerspectiveCamera):
            raise TypeError(
                f"camera: expected a WeakPerspectiveCamera, got {type(camera).__name__}"
            )
        if basis is None:
            raise TypeError("basis: expected a (K, N, 3) tensor, got None")
        data = prepare(
            points2d, template, basis, visibility, self.gamma, check_values=self.check_values
        )
        if camera.batch_size != points2d.shape[0]:
            raise ValueError(
                f"camera: expected {points2d.shape[0]} cameras like points2d, "
                f"got {camera.batch_size}"
            )
        if camera.rotation.device != points2d.device:
            raise TypeError(
                f"camera: expected device {points2d.device} like points2d, "
                f"got {camera.rotation.device}"
            )
        if camera.rotation.dtype != points2d.dtype:  # cast like the other inputs
            camera = camera.to(dtype=points2d.dtype)
        data, valid = solvable(data)
        c = ridge_coefficients(data, camera.rotation, camera.translation, camera.scale)
        vertices = data.deform(c)
        projected = camera.project(vertices)
        return SolverOutput(
            camera.rotation,
            camera.translation,
            camera.scale,
            c,
            vertices,
            projected,
            data.objective(projected, c),
            torch.isfinite(c).all(-1) & valid,
            torch.zeros(c.shape[0], dtype=torch.int64, device=c.device),
        )
