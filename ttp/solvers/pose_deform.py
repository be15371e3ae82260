r"""The pose-and-deformation layer of TTP: :class:`PoseDeformSolver`."""

from __future__ import annotations

import torch
from torch import nn

from ttp.geometry import WeakPerspectiveCamera
from ttp.geometry.validation import all_finite, check_choice, check_tensor

from . import _weak_perspective as wp
from ._inputs import Correspondences, prepare
from ._solve import SolveOptions, ridge_coefficients, solvable, solve
from .output import SolverOutput

__all__ = ["PoseDeformSolver"]

METHODS = ("joint", "alternate")


class PoseDeformSolver(nn.Module):
    r"""The weak-perspective camera and deformation coefficients that best explain 2D points.

    Per sample it minimises

    .. math::
        l(R, t, s, c) = \sum_i v_i \| u_i - (s\,(R(T_i + B_i c))_{xy} + t) \|^2
        + \gamma \|c\|^2

    over :math:`R \in SO(3)`, :math:`t`, :math:`s > 0` and :math:`c \in \mathbb{R}^K`, and is
    differentiable with respect to ``points2d``, ``visibility``, ``template``, ``basis`` and a
    tensor ``gamma``. Visibilities weight the squared residuals linearly, as the paper writes.

    Methods:

    - ``"joint"`` (default): a closed-form start (the affine camera fit of the template, then
      one ridge solve) refined by damped Newton / Levenberg-Marquardt over all of
      :math:`(R, t, s, c)` jointly, with the implicit backward of
      ``ttp.solvers.implicit``. It reaches the joint minimum of :math:`l`.
    - ``"alternate"``: the paper's scheme, ``n_iters`` rounds of a pose solve
      (:class:`~ttp.solvers.PoseSolver` on the current shape) then the ridge solve, from
      :math:`c = 0`, each round after the first starting from the previous round's pose
      instead of the ``init`` start (native backend); differentiated through the unrolled
      rounds (each pose solve implicitly). It need not reach the joint minimum.

    Args:
        n_iters: rounds of the ``"alternate"`` method (default 4, the paper's); an error with
            ``"joint"``, which has no rounds.
        gamma: the ridge weight (a float, or a tensor to learn it).
        method: ``"joint"`` or ``"alternate"``.
        scale: ``"joint"`` (solve translation and scale) or ``"std"`` (fix them to the mean and
            standard deviation of the points, as the paper does).
        backend: the pose solver, ``"native"`` or ``"theseus"``.
        init: the start of the pose solves, ``"closed_form"``, ``"identity"`` or ``"random"``.
        max_iters: the most Newton/LM iterations per solve.
        tol: stop when the Newton decrement falls below it relative to the cost (default
            ``10 eps`` of the dtype); Theseus' relative error tolerance with
            ``backend="theseus"``.
        check_values: also check the inputs are finite and visibilities in [0, 1].
        generator: the random generator for ``init="random"``.

    Example:
        >>> from ttp.geometry import WeakPerspectiveCamera, random_rotation
        >>> g = torch.Generator().manual_seed(0)
        >>> T = torch.randn(100, 3, generator=g, dtype=torch.float64)
        >>> basis = 0.3 * torch.randn(4, 100, 3, generator=g, dtype=torch.float64)
        >>> c = torch.randn(8, 4, generator=g, dtype=torch.float64)
        >>> R = random_rotation(8, generator=g, dtype=torch.float64)
        >>> cam = WeakPerspectiveCamera(R, torch.zeros(8, 2, dtype=torch.float64),
        ...                             torch.ones(8, dtype=torch.float64))
        >>> u = cam.project(T + torch.einsum("knd,bk->bnd", basis, c))
        >>> out = PoseDeformSolver(gamma=0.0)(u, T, basis)
        >>> torch.allclose(out.coefficients, c), bool(out.converged.all())
        (True, True)
    """

    def __init__(
        self,
        *,
        n_iters: int | None = None,
        gamma: float | torch.Tensor = 1e-2,
        method: str = "joint",
        scale: str = "joint",
        backend: str = "native",
        init: str = "closed_form",
        max_iters: int = 100,
        tol: float | None = None,
        check_values: bool = True,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        check_choice(method, "method", METHODS)
        if method == "joint" and n_iters is not None:
            raise ValueError(
                f'n_iters: only the "alternate" method has rounds, got n_iters={n_iters!r} '
                'with method="joint"'
            )
        n_iters = 4 if n_iters is None else n_iters
        if isinstance(n_iters, bool) or not isinstance(n_iters, int) or n_iters < 1:
            raise ValueError(f"n_iters: expected a positive int, got {n_iters!r}")
        self.options = SolveOptions(scale, backend, init, max_iters, tol, generator)
        self.n_iters = n_iters
        self.gamma = gamma
        self.method = method
        self.check_values = check_values

    def forward(
        self,
        points2d: torch.Tensor,
        template: torch.Tensor,
        basis: torch.Tensor | None = None,
        visibility: torch.Tensor | None = None,
        *,
        initial: SolverOutput | None = None,
    ) -> SolverOutput:
        """Solve.

        Args:
            points2d: (B, N, 2) image points, NDC. Its dtype is the solve's: the other
                inputs of another floating dtype are cast to it.
            template: (N, 3) or (B, N, 3) template vertices.
            basis: (K, N, 3) or (B, K, N, 3) deformation basis, or None (rigid, K = 0).
            visibility: (B, N) weights in [0, 1] (bool: 0 or 1), or None for all ones.
            initial: a warm start for the ``"joint"`` method with the native backend: a
                previous output for the same B and K (its rotation, translation, scale and
                coefficients, detached) replaces the closed-form start. Near the solution,
                for example between the evaluations of an outer optimisation whose
                parameters change a little, the solve then takes fewer iterations. None:
                the ``init`` start. Its values are checked finite with ``check_values``.

        Returns:
            The :class:`~ttp.solvers.SolverOutput`.
        """
        data = prepare(
            points2d, template, basis, visibility, self.gamma, check_values=self.check_values
        )
        data, valid = solvable(data)
        start = None if initial is None else self._warm_start(initial, data)
        if self.method == "joint" or data.num_modes == 0:
            out = solve(data, self.options, start)
            c, converged, iterations = out.coefficients, out.converged, out.iterations
        else:
            c = data.points2d.new_zeros(data.points2d.shape[0], data.num_modes)
            iterations, previous = 0, None
            for _ in range(self.n_iters):
                rigid = Correspondences(
                    data.points2d,
                    data.visibility,
                    data.deform(c),
                    data.basis[..., :0, :, :],
                    data.gamma,
                )
                out = solve(rigid, self.options, previous)
                c = ridge_coefficients(data, out.rotation, out.translation, out.scale)
                if self.options.backend == "native":  # the next round starts at this pose
                    previous = _detached_state(
                        out.rotation, out.translation, out.scale, c[:, :0], c
                    )
                iterations = iterations + out.iterations
            converged = out.converged
        vertices = data.deform(c)
        camera = WeakPerspectiveCamera(out.rotation, out.translation, out.scale, check=False)
        projected = camera.project(vertices)
        cost = data.objective(projected, c)
        return SolverOutput(
            out.rotation,
            out.translation,
            out.scale,
            c,
            vertices,
            projected,
            cost,
            converged & valid,
            iterations,
        )

    def _warm_start(self, initial: SolverOutput, data: Correspondences) -> wp.State:
        """The detached solver state of a previous output, checked against ``data``."""
        if not isinstance(initial, SolverOutput):
            raise TypeError(f"initial: expected a SolverOutput, got {type(initial).__name__}")
        if self.method != "joint" and data.num_modes:
            raise ValueError('initial: a warm start needs method="joint"')
        if self.options.backend != "native":
            raise ValueError('initial: a warm start needs backend="native"')
        batch, k = data.points2d.shape[0], data.num_modes
        sizes = {"B": batch, "K": k}
        check_tensor(initial.rotation, "initial.rotation", ("B", 3, 3), sizes=sizes)
        check_tensor(initial.translation, "initial.translation", ("B", 2), sizes=sizes)
        check_tensor(initial.scale, "initial.scale", ("B",), sizes=sizes)
        check_tensor(initial.coefficients, "initial.coefficients", ("B", "K"), sizes=sizes)
        state = _detached_state(
            initial.rotation,
            initial.translation,
            initial.scale,
            initial.coefficients,
            data.points2d,
        )
        if self.check_values and not all_finite(  # one host sync, none with check_values off
            torch.cat([x.reshape(-1) for x in state])
        ):
            raise ValueError("initial: expected finite values")
        return state


def _detached_state(
    rotation: torch.Tensor,
    translation: torch.Tensor,
    scale: torch.Tensor,
    coefficients: torch.Tensor,
    like: torch.Tensor,
) -> wp.State:
    """The solver state (log-scale) of a camera and coefficients, detached, in ``like``'s
    dtype and device: a warm start."""
    kw = {"dtype": like.dtype, "device": like.device}
    return wp.State(
        rotation.detach().to(**kw),
        translation.detach().to(**kw),
        scale.detach().to(**kw).clamp(min=torch.finfo(like.dtype).tiny).log(),
        coefficients.detach().to(**kw),
    )
