r"""The ``backend="theseus"`` pose solve: the same objective in theseus-ai.

This is the one module of ``ttp`` that imports theseus. The objective is a
:class:`theseus.TheseusLayer` over a :class:`theseus.SO3` rotation and :class:`theseus.Vector`
translation, log-scale and coefficients, with one custom cost function whose Jacobians are the
analytic ones of ``ttp.solvers._weak_perspective`` (Theseus' right perturbation
:math:`R \exp(\hat\delta)`, so the rotation block is the left-perturbation block times
:math:`R`), plus a ridge prior on the coefficients, solved by Theseus' Levenberg-Marquardt and
differentiated with its ``backward_mode="implicit"``.

Where it differs from the native backend, and why native is the default:

- Theseus' implicit backward is one Gauss-Newton step at the solution: exact for zero-residual
  problems, approximate otherwise (the residuals' second-order terms are dropped). The native
  backward uses the exact Hessian.
- Theseus stops a whole batch on the change of the (weighted) error; the native solver stops
  each sample on its Newton decrement and polishes with an undamped step.
- Residuals are weighted by :math:`\sqrt{v}`, whose derivative at :math:`v = 0` is infinite; a
  square root with a finite derivative there keeps zero-visibility points from making NaN
  gradients.
"""

from __future__ import annotations

import torch

from .._optional import require
from . import _weak_perspective as wp
from ._inputs import Correspondences


class _SqrtFiniteGrad(torch.autograd.Function):
    """``sqrt(x)`` for ``x >= 0`` whose derivative at 0 is finite (0.5 / sqrt(tiny))."""

    @staticmethod
    def forward(x):
        return x.clamp(min=0).sqrt()

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx, grad):
        (root,) = ctx.saved_tensors
        return grad * 0.5 / root.clamp(min=torch.finfo(root.dtype).tiny ** 0.5)


def _data_and_state(cost) -> tuple[Correspondences, wp.State]:
    """The cost function's Theseus variables as the native solver's data and state."""
    b, n = cost.points2d.shape[0], cost.points2d.shape[1] // 2
    k = cost.basis.shape[1] // (3 * n)
    points2d = cost.points2d.tensor.reshape(b, n, 2)
    data = Correspondences(
        points2d,
        cost.root_visibility.tensor**2,
        cost.template.tensor.reshape(b, n, 3),
        cost.basis.tensor.reshape(b, k, n, 3),
        points2d.new_zeros(()),
    )
    c = cost.coefficients.tensor if cost.coefficients is not None else points2d.new_zeros(b, 0)
    state = wp.State(cost.rotation.tensor, cost.translation.tensor, cost.log_scale.tensor[:, 0], c)
    return data, state


def _weighted_residual(cost, data: Correspondences, projected: torch.Tensor) -> torch.Tensor:
    """(B, 2N) ``sqrt(v_i) (u_i - projected_i)``."""
    r = (data.points2d - projected) * cost.root_visibility.tensor[..., None]
    return r.reshape(r.shape[0], -1)


def _residual_jacobians(cost) -> tuple[list[torch.Tensor], torch.Tensor]:
    """The Jacobians of the weighted residual for the optimised variables, in Theseus'
    right-perturbation convention, and the residual."""
    data, state = _data_and_state(cost)
    F, lifted = wp.lifted_jacobian(state), wp.lift(data)
    projected = wp.apply_lifted(lifted, wp.projection_matrix(F, state.translation))
    equation = "bpem,nm->bnep" if lifted.ndim == 2 else "bpem,bnm->bnep"
    J = torch.einsum(equation, F, lifted)  # (B, N, 2, 6 + K), left perturbation
    J = -cost.root_visibility.tensor[..., None, None] * J
    b = J.shape[0]
    blocks = {
        "rotation": J[..., :3] @ state.rotation[:, None],
        "translation": J[..., 3:5],
        "log_scale": J[..., 5:6],
        "coefficients": J[..., 6:],
    }
    jacobians = [blocks[n].reshape(b, -1, blocks[n].shape[-1]) for n in cost.optimised]
    return jacobians, _weighted_residual(cost, data, projected)


_VARIABLES = ("rotation", "translation", "log_scale", "coefficients")
_AUX = ("points2d", "root_visibility", "template", "basis")


def _cost_function_class():
    """The cost function class (defined on demand: its base class is theseus')."""
    th = require("theseus", 'backend="theseus"')

    class WeakPerspectiveReprojection(th.CostFunction):
        """``sqrt(v_i) (u_i - s (R (T_i + B_i c))_xy - t)``, stacked to (B, 2N)."""

        def __init__(
            self, rotation, translation, log_scale, coefficients, aux, weight, solved, name=None
        ):
            super().__init__(weight, name=name)
            self.solved = frozenset(solved)
            self.rotation, self.translation = rotation, translation
            self.log_scale, self.coefficients = log_scale, coefficients
            self.points2d, self.root_visibility, self.template, self.basis = aux
            values = (rotation, translation, log_scale, coefficients)
            self.optimised = [
                n for n, v in zip(_VARIABLES, values, strict=True)
                if v is not None and n in self.solved
            ]  # fmt: skip
            self.register_optim_vars(self.optimised)
            fixed = [n for n in ("translation", "log_scale") if n not in self.solved]
            self.register_aux_vars([*_AUX, *fixed])

        def error(self):
            data, state = _data_and_state(self)
            F = wp.lifted_jacobian(state)
            A = wp.projection_matrix(F, state.translation)
            return _weighted_residual(self, data, wp.apply_lifted(wp.lift(data), A))

        def jacobians(self):
            return _residual_jacobians(self)

        def dim(self):
            return self.points2d.shape[1]

        def _copy_impl(self, new_name=None):
            values = (self.rotation, self.translation, self.log_scale, self.coefficients)
            aux = (self.points2d, self.root_visibility, self.template, self.basis)
            return WeakPerspectiveReprojection(
                *(None if v is None else v.copy() for v in values),
                tuple(v.copy() for v in aux),
                self.weight.copy(),
                self.solved,
                name=new_name,
            )

    return WeakPerspectiveReprojection


def _levenberg_marquardt_class():
    th = require("theseus", 'backend="theseus"')

    class LevenbergMarquardt(th.LevenbergMarquardt):
        """Theseus' LM, except that one rejected step (error exactly unchanged) does not
        stop a sample: Theseus' relative-change test would stop it there, away from the
        minimum, on large-residual problems. Three rejections in a row (the damping grown
        1331-fold, so the step is a tiny gradient step that still fails) mean the rounding
        floor and do stop it; converged samples stay converged (Theseus freezes them)."""

        def reset(self, **kwargs):
            super().reset(**kwargs)
            self._stopped = None
            self._rejections = None

        def _check_convergence(self, err, last_err):
            unchanged = err == last_err
            if getattr(self, "_rejections", None) is None:
                self._rejections = torch.zeros_like(err, dtype=torch.int64)
            self._rejections = torch.where(unchanged, self._rejections + 1, 0)
            exact = err.abs() < self.params.abs_err_tolerance
            moved = ~unchanged | exact
            converged = super()._check_convergence(err, last_err) & moved
            converged = converged | (self._rejections >= 3)
            if getattr(self, "_stopped", None) is not None:
                converged = converged | self._stopped
            self._stopped = converged
            return converged

    return LevenbergMarquardt


def _variables(th, data: Correspondences, start, solve_similarity: bool, fixed):
    """The optimised variables (the similarity's as auxiliary ones when it is fixed) and the
    auxiliary data of the cost."""
    b, n = data.points2d.shape[:2]
    k = data.num_modes
    rotation = th.SO3(tensor=start.rotation, name="rotation")
    if solve_similarity:
        translation = th.Vector(tensor=start.translation, name="translation")
        log_scale = th.Vector(tensor=start.log_scale[:, None], name="log_scale")
    else:
        translation = th.Variable(fixed[0], name="translation_fixed")
        log_scale = th.Variable(fixed[1][:, None], name="log_scale_fixed")
    coefficients = th.Vector(tensor=start.coefficients, name="coefficients") if k else None
    aux = (
        th.Variable(data.points2d.reshape(b, 2 * n), name="points2d"),
        th.Variable(_SqrtFiniteGrad.apply(data.visibility), name="root_visibility"),
        th.Variable(data.template.expand(b, n, 3).reshape(b, 3 * n), name="template"),
        th.Variable(data.basis.expand(b, k, n, 3).reshape(b, 3 * k * n), name="basis"),
    )
    return (rotation, translation, log_scale, coefficients), aux


def _objective(th, data: Correspondences, start, variables, aux, solved):
    """The reprojection cost plus, with modes, the ridge prior on the coefficients."""
    dtype, b = data.points2d.dtype, data.points2d.shape[0]
    one = th.ScaleCostWeight(torch.ones((), dtype=dtype, device=data.points2d.device))
    objective = th.Objective(dtype=dtype)
    objective.add(_cost_function_class()(*variables, aux, one, solved, name="reprojection"))
    if data.num_modes:
        ridge = _SqrtFiniteGrad.apply(data.ridge_weight).expand(b, 1).contiguous()
        prior_weight = th.ScaleCostWeight(th.Variable(ridge, name="ridge"))
        zero = th.Vector(tensor=torch.zeros_like(start.coefficients), name="zero")
        objective.add(th.Difference(variables[3], zero, prior_weight, name="ridge_prior"))
    return objective


def _layer(th, objective, *, max_iters: int, tol: float, spread: torch.Tensor, num_points: int):
    """The TheseusLayer with this module's Levenberg-Marquardt and its stopping floors."""
    dtype = spread.dtype
    eps = torch.finfo(dtype).eps
    # Theseus' relative test is 0/0 on an exact start; an absolute floor at rounding level.
    exact_fit = float(((100 * eps) ** 2 * spread.mean()).clamp(min=torch.finfo(dtype).tiny))
    optimizer = _levenberg_marquardt_class()(
        objective,
        max_iterations=max_iters,
        abs_err_tolerance=exact_fit,
        # Theseus stops on the relative change of the error, whose rounding over 2N squared
        # residuals is about eps sqrt(2N): below that (float32) it would never stop.
        rel_err_tolerance=max(tol, 4 * eps * (2 * num_points) ** 0.5),
        step_size=1.0,
    )
    layer = th.TheseusLayer(optimizer)
    layer.to(device=spread.device, dtype=dtype)
    return layer


#: Theseus' optimiser settings for the layer's forward.
_OPTIMIZER_KWARGS = {
    "backward_mode": "implicit",
    "damping": 1e-3,
    "adaptive_damping": True,
    # Accept any step that lowers the error (the default, a gain ratio above 0.1, rejects the
    # useful steps of large-residual problems and then reports convergence when the error
    # stops changing), damping scaled like the native one.
    "damping_accept": 1e-4,
    "ellipsoidal_damping": True,
    "track_best_solution": False,
}


def _stationary(
    final: wp.State,
    data: Correspondences,
    free: tuple[bool, ...],
    spread: torch.Tensor,
    solve_similarity: bool,
) -> torch.Tensor:
    """(B,) bool: the Newton decrement of the Gauss-Newton model at the solution is below
    eps^(3/4) of the cost. Theseus reports CONVERGED when the error stops changing, which also
    happens after a run of rejected steps away from a minimum."""
    dtype = spread.dtype
    eps = torch.finfo(dtype).eps
    lin = wp.linearise(final, data)
    A = wp.restrict(lin.hessian, free)
    g = wp.restrict(lin.gradient, free)
    diag = A.diagonal(dim1=-2, dim2=-1)
    floor = eps * diag.amax(-1, keepdim=True) + torch.finfo(dtype).tiny ** 0.5
    L, info = torch.linalg.cholesky_ex(A + torch.diag_embed(floor.expand_as(diag)))
    decrement = (torch.cholesky_solve(g.unsqueeze(-1), L).squeeze(-1) * g).sum(-1)
    stationary = (info == 0) & (decrement <= eps**0.75 * lin.cost + (100 * eps) ** 2 * spread)
    from ._solve import explains_data, well_posed

    explained = explains_data(data, lin.cost) if solve_similarity else torch.ones_like(stationary)
    return stationary & well_posed(data, A) & explained & torch.isfinite(lin.cost)


def theseus_solve(
    data: Correspondences,
    *,
    free: tuple[bool, ...],
    init: str,
    scale_mode: str,
    max_iters: int,
    tol: float,
    generator: torch.Generator | None,
    fixed: tuple[torch.Tensor, torch.Tensor],
):
    """Solve with Theseus' LM from the same start as the native backend; returns ``Solved``."""
    th = require("theseus", 'backend="theseus"')

    from ._solve import Solved, initial_state

    b, n = data.points2d.shape[:2]
    k = data.num_modes
    with torch.no_grad():
        detached = Correspondences(*(x.detach() for x in data))
        start = initial_state(detached, init=init, scale_mode=scale_mode, generator=generator)
        spread = (detached.visibility * (detached.points2d**2).sum(-1)).sum(-1)
    solve_similarity = bool(free[3])
    solved = {"rotation", "coefficients"}
    if solve_similarity:
        solved |= {"translation", "log_scale"}
    variables, aux = _variables(th, data, start, solve_similarity, fixed)
    objective = _objective(th, data, start, variables, aux, solved)
    layer = _layer(th, objective, max_iters=max_iters, tol=tol, spread=spread, num_points=n)
    suffix = "" if solve_similarity else "_fixed"
    inputs = {
        "rotation": start.rotation,
        f"translation{suffix}": start.translation if solve_similarity else fixed[0],
        f"log_scale{suffix}": (start.log_scale if solve_similarity else fixed[1])[:, None],
    }
    if k:
        inputs["coefficients"] = start.coefficients
    solution, info = layer.forward(inputs, optimizer_kwargs=_OPTIMIZER_KWARGS)
    R = solution["rotation"]
    if solve_similarity:
        t, log_s = solution["translation"], solution["log_scale"][:, 0]
    else:
        t, log_s = fixed[0], fixed[1]
    c = solution["coefficients"] if k else data.points2d.new_zeros(b, 0)
    with torch.no_grad():
        final = wp.State(R.detach(), t.detach(), log_s.detach(), c.detach())
        converged = _stationary(final, detached, free, spread, solve_similarity)
    iterations = info.converged_iter.to(device=data.points2d.device)
    return Solved(R, t, log_s.exp(), c, converged, iterations)
