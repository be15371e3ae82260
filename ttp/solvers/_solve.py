"""The solve shared by the pose-only and the pose-and-deformation solvers: initialise, run
Levenberg-Marquardt (native or Theseus), check well-posedness, attach the implicit backward."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from ttp._optional import require
from ttp.geometry import random_rotation
from ttp.geometry.validation import check_choice

from . import _weak_perspective as wp
from ._inputs import Correspondences
from .implicit import ImplicitSolution

SCALE_MODES = ("joint", "std")
BACKENDS = ("native", "theseus")
INITS = ("closed_form", "random", "identity")


@dataclass(frozen=True)
class SolveOptions:
    """The options every solver shares, checked once (see :class:`~ttp.solvers.PoseSolver`)."""

    scale: str = "joint"
    backend: str = "native"
    init: str = "closed_form"
    max_iters: int = 100
    tol: float | None = None
    generator: torch.Generator | None = None

    def __post_init__(self) -> None:
        check_choice(self.scale, "scale", SCALE_MODES)
        check_choice(self.backend, "backend", BACKENDS)
        check_choice(self.init, "init", INITS)
        if self.backend == "theseus":
            require("theseus", 'backend="theseus"')  # fail at construction, naming the extra
        if not isinstance(self.max_iters, int) or self.max_iters < 1:
            raise ValueError(f"max_iters: expected a positive int, got {self.max_iters!r}")
        if self.tol is not None and not (isinstance(self.tol, (int, float)) and self.tol >= 0):
            raise ValueError(f"tol: expected None or a non-negative float, got {self.tol!r}")


class Solved(NamedTuple):
    rotation: torch.Tensor  # (B, 3, 3)
    translation: torch.Tensor  # (B, 2)
    scale: torch.Tensor  # (B,)
    coefficients: torch.Tensor  # (B, K)
    converged: torch.Tensor  # (B,) bool
    iterations: torch.Tensor  # (B,) int64


def fixed_similarity(data: Correspondences) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's fixed camera centre and scale: the visibility-weighted mean of u and the
    pooled standard deviation of its coordinates (``torch.std`` of u, weighted), as log-scale.
    Differentiable in u and v."""
    v = data.visibility
    total = v.sum(-1)
    total = torch.where(total > 0, total, torch.ones_like(total))  # no points: mean 0, finite
    mean = (v[..., None] * data.points2d).sum(1) / total[:, None]
    centred = data.points2d - mean[:, None]
    var = (v * (centred * centred).sum(-1)).sum(-1) / (2 * total)
    return mean, 0.5 * torch.log(var.clamp(min=torch.finfo(v.dtype).tiny))


def free_mask(num_modes: int, scale_mode: str) -> tuple[bool, ...]:
    """(6 + K) bools, the solved local coordinates: rotation always, translation and scale
    unless held at the paper's fixed values, and every coefficient."""
    similarity = scale_mode == "joint"
    return (True,) * 3 + (similarity,) * 3 + (True,) * num_modes


def point_spread(data: Correspondences) -> tuple[torch.Tensor, torch.Tensor]:
    """``(spread, total)``, (B,) each: :math:`\\sum_i v_i |u_i - \\bar u|^2` about the visible
    points' weighted mean :math:`\\bar u`, and :math:`\\sum_i v_i` (floored at ``tiny``)."""
    v = data.visibility
    total = v.sum(-1).clamp(min=torch.finfo(v.dtype).tiny)
    mean = (v[..., None] * data.points2d).sum(1) / total[:, None]
    return (v * ((data.points2d - mean[:, None]) ** 2).sum(-1)).sum(-1), total


def well_posed(data: Correspondences, hessian: torch.Tensor) -> torch.Tensor:
    """(B,) whether the solve is determined: at least 4 effective points (Kish's
    ``(sum v)^2 / sum v^2``), image points that are not all one point (else the minimum is at
    scale 0 and the rotation is arbitrary), and a Gauss-Newton model whose correlation form
    (unit diagonal) has its smallest eigenvalue above ``sqrt(eps)`` (collinear or coincident 3D
    points, or a mode that the visible points cannot see, make it singular)."""
    v = data.visibility
    eps = torch.finfo(v.dtype).eps
    effective = v.sum(-1) ** 2 / (v * v).sum(-1).clamp(min=torch.finfo(v.dtype).tiny)
    spread, total = point_spread(data)
    spread = spread / total
    magnitude = (v * (data.points2d**2).sum(-1)).sum(-1) / total
    spread_ok = spread > 1e3 * eps * magnitude + torch.finfo(v.dtype).tiny
    d = hessian.diagonal(dim1=-2, dim2=-1).clamp(min=torch.finfo(v.dtype).tiny).rsqrt()
    correlation = d[:, :, None] * hessian * d[:, None, :]
    smallest = torch.linalg.eigvalsh(correlation)[:, 0]
    return (effective >= 4 - 1e-6) & spread_ok & (smallest > eps**0.5)


def explains_data(data: Correspondences, cost: torch.Tensor) -> torch.Tensor:
    """(B,) whether the solution's cost is below the trivial one: the limit scale -> 0, every
    point projected to the visible points' mean (c = 0), costs their spread
    :math:`\\sum_i v_i |u_i - \\bar u|^2` and is always available, so a minimum that does not
    beat it by at least ``sqrt(eps)`` of it is degenerate (its scale at the floor, or a
    stationary point above the trivial cost) and is not reported as converged. Only where
    the scale and translation are solved (``scale="joint"``): with them fixed the trivial
    solution is not available."""
    spread, _ = point_spread(data)
    return cost < (1 - torch.finfo(spread.dtype).eps ** 0.5) * spread


def ridge_coefficients(
    data: Correspondences, rotation: torch.Tensor, translation: torch.Tensor, scale: torch.Tensor
) -> torch.Tensor:
    r"""(B, K) the ridge solution for c with the camera fixed (differentiable in everything).

    .. math::
        c = \Big(\sum_i v_i M_i^\top M_i + \gamma I\Big)^{-1} \sum_i v_i M_i^\top
        \big(u_i - t - s (R T_i)_{xy}\big), \qquad M_i = s\,(R B_i)_{xy}

    solved by a batched Cholesky factorisation (a relative jitter of ``eps`` times the mean
    diagonal keeps it defined when ``gamma = 0`` and a mode is invisible).
    """
    k = data.num_modes
    if k == 0:
        return data.points2d.new_zeros(data.points2d.shape[0], 0)
    batch, n = data.points2d.shape[:2]
    # M_i = s (R B_i)_xy for the image rows only: (B, K, N, 2), flattened to (B, K, 2N).
    rows = scale[:, None, None] * rotation[:, :2]  # (B, 2, 3)
    equation = "knd,bed->bkne" if data.basis.ndim == 3 else "bknd,bed->bkne"
    M = torch.einsum(equation, data.basis, rows).reshape(batch, k, 2 * n)
    r0 = data.points2d - translation[:, None] - data.template @ rows.transpose(-1, -2)
    vM = (M.reshape(batch, k, n, 2) * data.visibility[:, None, :, None]).reshape(batch, k, 2 * n)
    normal = vM @ M.transpose(-1, -2)
    rhs = (vM @ r0.reshape(batch, 2 * n, 1)).squeeze(-1)
    gamma = data.ridge_weight
    eye = torch.eye(k, dtype=normal.dtype, device=normal.device)
    jitter = torch.finfo(normal.dtype).eps * normal.diagonal(dim1=-2, dim2=-1).mean(-1)
    system = normal + (gamma + jitter[:, None] + torch.finfo(normal.dtype).tiny)[..., None] * eye
    L = torch.linalg.cholesky(system)
    return torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)


def initial_state(
    data: Correspondences,
    *,
    init: str,
    scale_mode: str,
    generator: torch.Generator | None,
    fixed: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> wp.State:
    """The start of the LM solve (no autograd graph). ``closed_form``: the affine camera fit
    of the template, then the ridge solve for c with that camera fixed. ``fixed`` (the
    :func:`fixed_similarity` of ``data``) is computed when None."""
    batch, k = data.points2d.shape[0], data.num_modes
    dtype, device = data.points2d.dtype, data.points2d.device
    c = data.points2d.new_zeros(batch, k)
    mean, log_std = fixed_similarity(data) if fixed is None else fixed
    if init == "closed_form":
        R, t, s = wp.closed_form_pose(data.points2d, data.deform(c), data.visibility)
        log_s = s.log()
        if k:
            c = ridge_coefficients(data, R, t, s)
    else:
        if init == "random":
            R = random_rotation(batch, generator=generator, dtype=dtype).to(device)
        else:
            R = torch.eye(3, dtype=dtype, device=device).expand(batch, 3, 3).clone()
        t, log_s = mean, log_std
    if scale_mode == "std":
        t, log_s = mean, log_std
    return wp.State(R, t, log_s, c)


def solvable(data: Correspondences) -> tuple[Correspondences, torch.Tensor]:
    """``(data, valid)``: the samples whose inputs are finite and below ``finfo.max ** 0.25``
    in magnitude (so that the normal equations cannot overflow) are ``valid`` (B,) bool; the
    others are replaced by an empty problem (points 0, visibility 0, which the solve handles
    and reports as not converged) so that no NaN, Inf or overflow reaches the linear algebra.
    Gradients to the replaced samples' inputs are zero."""
    points2d, visibility, template, basis, gamma = data
    bound = torch.finfo(points2d.dtype).max ** 0.25

    def within(x: torch.Tensor, batched: bool) -> torch.Tensor:
        if x.numel() == 0:  # (B,) for a batched input, even B = 0 or K = 0
            shape = (x.shape[0],) if batched else ()
            return torch.ones(shape, dtype=torch.bool, device=x.device)
        if batched:  # one flag per sample
            return x.abs().amax(dim=tuple(range(1, x.ndim))) <= bound
        return x.abs().amax() <= bound

    template_ok = within(template, template.ndim == 3)  # () shared, (B,) batched
    basis_ok = within(basis, basis.ndim == 4)
    gamma_ok = within(gamma, gamma.ndim == 1)
    valid = within(points2d, True) & within(visibility, True) & template_ok & basis_ok & gamma_ok
    if visibility.numel():  # negative weights make the normal equations indefinite
        valid = valid & (visibility.amin(-1) >= 0)
    if bool(valid.all()):
        return data, valid
    zero = points2d.new_zeros(())
    template = torch.where(template_ok.reshape(-1, 1, 1), template, zero)
    basis = torch.where(basis_ok.reshape(-1, 1, 1, 1), basis, zero)
    replaced = Correspondences(
        torch.where(valid[:, None, None], points2d, zero),
        torch.where(valid[:, None], visibility, zero),
        template.reshape(data.template.shape),
        basis.reshape(data.basis.shape),
        torch.where(gamma_ok, gamma, zero),
    )
    return replaced, valid


def solve(data: Correspondences, options: SolveOptions, initial: wp.State | None = None) -> Solved:
    """Solve for (R, t, s, c) (c empty when rigid) and return differentiable outputs. The
    callers pass ``data`` through :func:`solvable` first. ``initial`` (native backend only)
    replaces the start of ``options.init``: a warm start, e.g. a previous solve's solution."""
    scale_mode, init, backend = options.scale, options.init, options.backend
    max_iters, tol, generator = options.max_iters, options.tol, options.generator
    free = free_mask(data.num_modes, scale_mode)
    tol = wp.default_tolerance(data.points2d.dtype) if tol is None else tol
    fixed_t, fixed_log_s = fixed_similarity(data)
    if backend == "theseus":
        from .theseus_backend import theseus_solve

        return theseus_solve(
            data,
            free=free,
            init=init,
            scale_mode=scale_mode,
            max_iters=max_iters,
            tol=tol,
            generator=generator,
            fixed=(fixed_t, fixed_log_s),
        )

    with torch.no_grad():
        detached = Correspondences(*(x.detach() for x in data))
        mom = wp.moments(detached)
        if initial is None:
            start = initial_state(
                detached,
                init=init,
                scale_mode=scale_mode,
                generator=generator,
                fixed=(fixed_t.detach(), fixed_log_s.detach()),
            )
        elif scale_mode == "std":  # the fixed translation and scale are the data's
            start = wp.State(
                initial.rotation, fixed_t.detach(), fixed_log_s.detach(), initial.coefficients
            )
        else:
            start = initial
        sol = wp.levenberg_marquardt(start, detached, free, max_iters=max_iters, tol=tol, mom=mom)
        converged = sol.converged & well_posed(detached, sol.hessian)
        if scale_mode == "joint":  # the trivial solution needs a free scale and translation
            converged = converged & explains_data(detached, sol.cost)

    R, t, log_s, c = ImplicitSolution.apply(
        free,
        data.points2d,
        data.visibility,
        data.template,
        data.basis,
        data.gamma,
        fixed_t,
        fixed_log_s,
        *sol.state,
        sol.exact_hessian,
    )
    return Solved(R, t, log_s.exp(), c, converged, sol.iterations)
