r"""Learning a template and a deformation basis from 2D points by gradient descent through
:class:`~ttp.solvers.PoseDeformSolver` (a variable-projection method: every evaluation solves
each image's camera and coefficients, and the gradient reaches the template and basis through
the solver's implicit backward)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from ttp.geometry.validation import check_choice
from ttp.solvers import PoseDeformSolver, SolverOutput

from ._checks import (
    _check_points,
    _check_values,
    _masked,
    _non_negative_float,
    _positive_int,
    _spread,
)
from .factorization import RigidFactorization, rigid_factorization
from .model import DeformableShapeModel
from .prior_free import prior_free_shapes

__all__ = ["FitHistory", "fit_shape_model"]

SCHEDULES = ("incremental", "joint")
INITS = ("prior_free", "rigid", "factorization")
OPTIMIZERS = ("lbfgs", "adam")


@dataclass(frozen=True)
class FitHistory:
    """The record of :func:`fit_shape_model`, one entry per cost evaluation (a solve of every
    image and a backward).

    Attributes:
        loss: the normalised objective, ``sum_f cost_f / sum_f spread_f`` plus the camera prior
            term if any (0 is an exact fit).
        num_modes: the number of modes being learned at that evaluation.
        seconds: the time since the fit began.
        rigid: the :class:`RigidFactorization` the fit started from.
        gamma: the solver's ridge weight (``gamma`` times the mean image spread).
        rigid_loss: the normalised objective of the rigid factorisation itself (its costs
            over the same spread as ``loss``, without the prior), the baseline of ``loss``.
    """

    loss: tuple[float, ...]
    num_modes: tuple[int, ...]
    seconds: tuple[float, ...]
    rigid: RigidFactorization
    gamma: float
    rigid_loss: float


def _lifted_residual_modes(
    output: SolverOutput, points2d: torch.Tensor, visibility: torch.Tensor, count: int
) -> torch.Tensor:
    r"""(count, P, 3) the leading principal components of the residuals lifted to the object
    frame, :math:`R_f^\top [r_f; 0] / s_f` (visibility-weighted)."""
    residual = (points2d - output.projected) * visibility[..., None].sqrt()
    lifted = residual @ output.rotation[:, :2] / output.scale[:, None, None]
    frames, n = visibility.shape
    _, _, Vh = torch.linalg.svd(lifted.reshape(frames, 3 * n), full_matrices=False)
    return Vh[:count].reshape(-1, n, 3)


def _fixed_camera_basis(
    points2d: torch.Tensor,
    visibility: torch.Tensor,
    rigid: RigidFactorization,
    num_modes: int,
    ridge: float,
    iterations: int,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""(P, 3) template and (K, P, 3) basis fitted with the factorisation's cameras held fixed:
    alternating least squares on
    :math:`\sum_{f,i} v_{fi} \|u_{fi} - t_f - A_f (T_i + \sum_k c_{fk} B_{ki})\|^2
    + \gamma \|c_f\|^2` (:math:`A_f = s_f R_{f,xy}`), from small random coefficients. Each
    point's template and mode vectors are one linear solve; each frame's coefficients one
    ridge solve; the modes are rescaled to unit norm after each round (the coefficients take
    the scale), so the ridge cannot shrink them."""
    frames, n = visibility.shape
    k, dtype, device = num_modes, points2d.dtype, points2d.device
    rows = rigid.scale[:, None, None] * rigid.rotation[:, :2]  # (F, 2, 3)
    residual = points2d - rigid.translation[:, None]  # (F, P, 2)
    c = 0.1 * torch.randn(frames, k, generator=generator, dtype=dtype).to(device)
    gram = torch.einsum("fai,faj->fij", rows, rows)  # (F, 3, 3)
    eps, tiny = torch.finfo(dtype).eps, torch.finfo(dtype).tiny
    eye_z = torch.eye(3 * (k + 1), dtype=dtype, device=device)
    eye_c = torch.eye(k, dtype=dtype, device=device)
    for _ in range(iterations):
        w = torch.cat([torch.ones_like(c[:, :1]), c], 1)  # (F, K + 1)
        normal = torch.einsum("fp,fk,fl,fij->pkilj", visibility, w, w, gram)
        normal = normal.reshape(n, 3 * (k + 1), 3 * (k + 1))
        rhs = torch.einsum("fp,fk,fai,fpa->pki", visibility, w, rows, residual)
        jitter = eps * normal.diagonal(dim1=-2, dim2=-1).mean() + tiny
        z = torch.linalg.solve(normal + jitter * eye_z, rhs.reshape(n, -1, 1))
        z = z.reshape(n, k + 1, 3)
        template, basis = z[:, 0], z[:, 1:].transpose(0, 1)  # (P, 3), (K, P, 3)
        norms = basis.reshape(k, -1).norm(dim=-1).clamp(min=tiny)
        basis, c = basis / norms[:, None, None], c * norms
        M = torch.einsum("kpd,fad->fkpa", basis, rows) * visibility[:, None, :, None].sqrt()
        M = M.reshape(frames, k, 2 * n)
        r0 = (residual - template @ rows.transpose(1, 2)) * visibility[..., None].sqrt()
        system = M @ M.transpose(1, 2) + (ridge + tiny) * eye_c
        c = torch.linalg.solve(system, M @ r0.reshape(frames, 2 * n, 1)).squeeze(-1)
    return template, basis.contiguous()


def _principal_modes(shapes: torch.Tensor, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(P, 3) the mean of (F, P, 3) shapes and (count, P, 3) the leading principal modes of
    their deviations from it (unit norm, in the order of their singular values)."""
    frames, n = shapes.shape[:2]
    template = shapes.mean(0)
    _, _, Vh = torch.linalg.svd((shapes - template).reshape(frames, 3 * n), full_matrices=False)
    return template, Vh[:count].reshape(-1, n, 3).contiguous()


def _stage_budgets(iterations: int, num_modes: int, schedule: str) -> list[tuple[int, int]]:
    """``[(modes, evaluations), ...]``: incremental gives each of the first K - 1 stages
    ``iterations // (2K)`` and the last the rest; joint gives all to K modes."""
    if schedule == "joint" or num_modes <= 1:
        return [(num_modes, iterations)]
    early = max(1, iterations // (2 * num_modes))
    stages = [(k, early) for k in range(1, num_modes)]
    return [*stages, (num_modes, max(1, iterations - early * (num_modes - 1)))]


def fit_shape_model(
    points2d: torch.Tensor,
    visibility: torch.Tensor | None = None,
    num_modes: int = 4,
    iterations: int = 100,
    *,
    gamma: float = 1e-3,
    rank: int | None = None,
    init: str = "rigid",
    schedule: str = "incremental",
    camera_prior: float = 0.0,
    optimizer: str = "lbfgs",
    lr: float = 1e-2,
    max_solver_iters: int = 100,
    gauge_fix: bool | None = None,
    generator: torch.Generator | None = None,
    progress: bool = False,
    warm_start: bool = False,
) -> tuple[DeformableShapeModel, FitHistory]:
    r"""Learn a template and a K-mode basis for 2D points by gradient descent through the solve.

    Minimises over the template :math:`T` and basis :math:`B` the solved cost of every image,

    .. math::
        L(T, B) = \frac{\sum_f \min_{R_f, t_f, s_f, c_f} l_f(R_f, t_f, s_f, c_f; T, B)}
        {\sum_f \sum_i v_{fi} \|u_{fi} - \bar u_f\|^2},

    where :math:`l_f` is :class:`~ttp.solvers.PoseDeformSolver`'s objective with ridge weight
    ``gamma`` times the mean image spread (so ``gamma`` is dimensionless), on the normalised
    template and basis of :class:`DeformableShapeModel`, plus, when ``camera_prior`` is
    positive, :math:`\beta\, \frac1F \sum_f \|R_f - R^0_f\|_F^2`, which ties the solved
    rotations to the factorisation's :math:`R^0_f`. The inner minimum is solved per image at
    every evaluation, and the gradient of :math:`L` reaches :math:`T` and :math:`B` through the
    solver's implicit backward (for the cost term, at the inner minimum, it is the partial
    gradient with the cameras and coefficients held fixed).

    1. :func:`rigid_factorization` at ``rank`` gives the cameras :math:`R^0_f, s_f, t_f` and a
       rigid template.
    2. ``init="rigid"``: the model starts from the rigid template. With
       ``schedule="incremental"`` (coarse to fine, after Torresani et al.) modes are added one
       at a time, each initialised as the leading principal component of the current residuals
       lifted to the object frame, and all parameters are optimised after each addition; the
       first K - 1 stages take ``iterations // (2K)`` evaluations each and the last the rest.
       ``schedule="joint"`` initialises all K modes at once from the lifted residuals of the
       rigid fit.
       ``init="factorization"``: template and all K modes start from alternating least squares
       with the factorisation's cameras held fixed (a non-rigid factorisation; 100 rounds from
       small random coefficients), then are optimised jointly (``schedule`` is unused).
       ``init="prior_free"``: the template and the K leading principal modes of
       :func:`prior_free_shapes` for the factorisation's cameras (Dai, Li & He's nuclear-norm
       shapes), then optimised jointly (``schedule`` is unused).
    3. ``optimizer="lbfgs"`` (default; strong-Wolfe line search, each evaluation counted) or
       ``"adam"`` (learning rate ``lr``, one evaluation per step).

    The reprojection cost alone lets slow rotations of the object pass into the cameras (a
    per-frame solve cannot tell them apart, and a low-rank basis fits the rest better); a
    benchmark that compares shapes in one global frame then counts them as error.
    ``camera_prior`` and ``init="factorization"`` are the remedies for sequences whose
    factorisation cameras are good (see the NR-SfM page of the docs).

    Args:
        points2d: (F, P, 2) image points (frames of a sequence, or instances of a category).
            Entries with visibility 0 may hold anything, NaN included.
        visibility: (F, P) weights in [0, 1], or None for all ones.
        num_modes: K, the number of modes (0 learns a rigid shape).
        iterations: the number of cost evaluations (each one solve of all F images).
        gamma: the dimensionless ridge weight on the coefficients.
        rank: the rank of the initial factorisation; default ``min(3 max(K, 1), 6, P - 1,
            2F)`` (a rank-6 factorisation already gives good cameras on deforming shapes,
            where Tomasi-Kanade's rank 3 does not).
        init: ``"rigid"``, ``"factorization"`` or ``"prior_free"``.
        schedule: ``"incremental"`` or ``"joint"`` (with ``init="rigid"``).
        camera_prior: :math:`\beta \ge 0`, the weight of the rotation prior.
        optimizer: ``"lbfgs"`` or ``"adam"``.
        lr: the learning rate of Adam (L-BFGS takes unit steps with a line search).
        max_solver_iters: the most Newton iterations of each solve.
        gauge_fix: remove the rigid gauge from the basis (see :class:`DeformableShapeModel`);
            None: True, but False with ``init="factorization"`` (whose
            fixed cameras already set the gauge, and whose modes' gauge part is real motion).
        generator: the random generator of the factorisation's restarts (CPU); None uses one
            seeded with 0. The fit is deterministic for given inputs and generator state.
        progress: show a tqdm progress bar.
        warm_start: start every evaluation's solves from the previous evaluation's solution
            (within a stage) instead of the closed-form start. On the frames of a sequence
            it halves the iterations and reaches the same minima (:func:`fit` uses it); on
            independent images (CUB keypoints) it changed which minimum some images reach
            and saved no time, so it is off by default.

    Returns:
        The fitted :class:`DeformableShapeModel` (its solver has the scaled ``gamma``) and the
        :class:`FitHistory`.

    Raises:
        ShapeError: ``points2d`` is not (F, P, 2) or ``visibility`` not (F, P).
        TypeError: a non-tensor, a non-floating dtype, or mixed dtypes or devices.
        ValueError: a bad option, non-finite visible points, visibilities outside [0, 1].

    Note:
        Images whose solve is degenerate (fewer than 4 effective visible points) are kept in
        the cost; their ``converged`` is false in the model's later solves. The first-order
        gauge projection cannot remove large rotations hidden in a mode; the ridge keeps them
        small.

    Example:
        >>> from ttp.geometry import WeakPerspectiveCamera, random_rotation
        >>> g = torch.Generator().manual_seed(0)
        >>> kw = {"generator": g, "dtype": torch.float64}
        >>> truth = DeformableShapeModel(torch.randn(12, 3, **kw), torch.randn(1, 12, 3, **kw))
        >>> T, B = truth.normalized_template().detach(), truth.normalized_basis().detach()
        >>> shapes = T + 0.3 * torch.randn(30, 1, 1, **kw) * B
        >>> cam = WeakPerspectiveCamera(random_rotation(30, **kw),
        ...                             torch.zeros(30, 2, dtype=torch.float64),
        ...                             torch.ones(30, dtype=torch.float64))
        >>> model, history = fit_shape_model(cam.project(shapes), num_modes=1, iterations=30,
        ...                                  gamma=0.0)
        >>> model.num_modes, history.loss[0] > 1e-3, history.loss[-1] < 1e-10
        (1, True, True)
    """
    points2d, visibility = _check_points(points2d, visibility)
    frames, n = visibility.shape
    num_modes = _positive_int(num_modes, "num_modes", minimum=0)
    iterations = _positive_int(iterations, "iterations")
    gamma = _non_negative_float(gamma, "gamma")
    if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not lr > 0:
        raise ValueError(f"lr: expected a positive float, got {lr!r}")
    check_choice(init, "init", INITS)
    check_choice(schedule, "schedule", SCHEDULES)
    check_choice(optimizer, "optimizer", OPTIMIZERS)
    if isinstance(camera_prior, bool) or not isinstance(camera_prior, (int, float)):
        raise ValueError(f"camera_prior: expected a non-negative float, got {camera_prior!r}")
    if not camera_prior >= 0 or not math.isfinite(camera_prior):
        raise ValueError(f"camera_prior: expected a non-negative float, got {camera_prior!r}")
    if gauge_fix is None:
        gauge_fix = init != "factorization"
    max_solver_iters = _positive_int(max_solver_iters, "max_solver_iters")
    if rank is None:
        rank = max(3, min(3 * max(num_modes, 1), 6, n - 1, 2 * frames))
    _check_values(points2d, visibility)

    start_time = time.perf_counter()
    u = _masked(points2d.detach(), visibility.detach())
    v = visibility.detach()
    if generator is None:
        generator = torch.Generator().manual_seed(0)
    rigid = rigid_factorization(u, v, rank=rank, generator=generator)
    spread = _spread(u, v)
    total = spread.sum().clamp(min=torch.finfo(u.dtype).tiny)
    ridge = float(gamma * spread.mean())
    solver = PoseDeformSolver(gamma=ridge, max_iters=max_solver_iters, check_values=False)
    if init == "factorization" and num_modes:
        template, basis = _fixed_camera_basis(u, v, rigid, num_modes, ridge, 100, generator)
        model = DeformableShapeModel(template, basis, solver=solver, gauge_fix=gauge_fix)
        schedule = "joint"
    elif init == "prior_free":
        shapes = prior_free_shapes(u, rigid.rotation, rigid.scale, rigid.translation, v).shapes
        template, basis = _principal_modes(shapes / rigid.scale[:, None, None], num_modes)
        model = DeformableShapeModel(template, basis, solver=solver, gauge_fix=gauge_fix)
        schedule = "joint"
    else:
        model = DeformableShapeModel(rigid.template, solver=solver, gauge_fix=gauge_fix)

    losses: list[float] = []
    modes: list[int] = []
    seconds: list[float] = []
    stages = _stage_budgets(iterations, num_modes, schedule)
    from tqdm.auto import tqdm

    bar = tqdm(total=sum(b for _, b in stages), disable=not progress, desc="fit_shape_model")
    for count, budget in stages:
        if count > model.num_modes:
            with torch.no_grad():
                out = model.solve(u, v)
                model.add_modes(_lifted_residual_modes(out, u, v, count - model.num_modes))
        params = [model.template, model.basis]
        evaluations = 0
        # with warm_start, each evaluation's solve starts from the last one's solution (the
        # parameters move little between evaluations)
        last: list = [None]

        def loss_fn(last: list = last) -> torch.Tensor:
            out = model.solve(u, v, initial=last[0])
            if warm_start:
                last[0] = out
            loss = out.cost.sum() / total
            if camera_prior:
                prior = (out.rotation - rigid.rotation).square().sum((1, 2)).mean()
                loss = loss + camera_prior * prior
            return loss

        def record(loss: torch.Tensor, count: int = count) -> None:
            losses.append(float(loss.detach()))
            modes.append(count)
            seconds.append(time.perf_counter() - start_time)
            bar.update(1)
            bar.set_postfix(modes=count, loss=f"{losses[-1]:.3e}")

        if optimizer == "lbfgs":
            opt = torch.optim.LBFGS(
                params,
                lr=1.0,
                max_iter=budget,
                max_eval=budget,
                history_size=20,
                line_search_fn="strong_wolfe",
                tolerance_grad=1e-12,
                tolerance_change=1e-14,
            )

            def closure(opt: torch.optim.Optimizer = opt) -> torch.Tensor:
                opt.zero_grad()
                loss = loss_fn()
                loss.backward()
                record(loss)
                return loss

            opt.step(closure)
            evaluations = sum(1 for c in modes if c == count)
        else:
            opt = torch.optim.Adam(params, lr=lr)
            for _ in range(budget):
                opt.zero_grad()
                loss = loss_fn()
                loss.backward()
                record(loss)
                opt.step()
            evaluations = budget
        bar.update(max(0, budget - evaluations))
    bar.close()
    rigid_loss = float(rigid.cost.sum() / total)
    history = FitHistory(tuple(losses), tuple(modes), tuple(seconds), rigid, ridge, rigid_loss)
    return model, history
