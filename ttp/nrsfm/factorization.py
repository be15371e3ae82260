r"""Rigid factorisation with missing data: the cameras and rigid shape an NR-SfM fit starts
from."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ttp.geometry import affine_to_weak_perspective

from ._checks import _check_points, _check_values, _masked, _positive_int
from .model import _normalize_shape

__all__ = ["RigidFactorization", "rigid_factorization"]


@dataclass(frozen=True)
class RigidFactorization:
    """The output of :func:`rigid_factorization`.

    Attributes:
        template: (P, 3) the rigid shape, zero mean and unit RMS radius.
        rotation: (F, 3, 3) object-to-camera rotations.
        translation: (F, 2) translations, in the units of the points.
        scale: (F,) scales (positive).
        cost: (F,) visibility-weighted squared reprojection error of each image.
    """

    template: torch.Tensor
    rotation: torch.Tensor
    translation: torch.Tensor
    scale: torch.Tensor
    cost: torch.Tensor


def _impute_low_rank(
    points2d: torch.Tensor, visibility: torch.Tensor, rank: int, iterations: int
) -> torch.Tensor:
    """(F, P, 2) the points with missing (weighted) entries filled by a rank-``rank`` model of
    the centred measurement matrix (EM for weighted low-rank approximation)."""
    v = visibility[..., None]
    total = visibility.sum(-1).clamp(min=torch.finfo(points2d.dtype).tiny)
    mean = (v * points2d).sum(1) / total[:, None]
    filled = v * points2d + (1 - v) * mean[:, None]
    if bool((visibility == 1).all()):
        return filled
    frames, n = visibility.shape
    scale = (filled - filled.mean(1, keepdim=True)).square().mean()
    scale = scale.clamp(min=torch.finfo(points2d.dtype).tiny)
    for _ in range(iterations):
        mean = filled.mean(1, keepdim=True)
        matrix = (filled - mean).transpose(1, 2).reshape(2 * frames, n)
        U, S, Vh = torch.linalg.svd(matrix, full_matrices=False)
        low = (U[:, :rank] * S[:rank]) @ Vh[:rank]
        model = low.reshape(frames, 2, n).transpose(1, 2) + mean
        updated = v * points2d + (1 - v) * model
        change = (updated - filled).square().mean()
        filled = updated
        if change <= 10 * torch.finfo(points2d.dtype).eps * scale:
            break
    return filled


def _held_out_rank(
    points2d: torch.Tensor,
    visibility: torch.Tensor,
    largest: int,
    iterations: int,
    generator: torch.Generator,
    share: float = 0.1,
) -> int:
    """The imputation rank, from 3 to ``largest`` in steps of 3, whose EM fill predicts a
    held-out ``share`` of the visible entries best (RMS error)."""
    seen = visibility > 0
    held = torch.rand(visibility.shape, generator=generator, dtype=points2d.dtype) < share
    held = held.to(visibility.device) & seen
    if not bool(held.any()):
        return largest
    train = torch.where(held, torch.zeros_like(visibility), visibility)
    best, best_error = largest, math.inf
    for rank in (*range(3, largest, 3), largest):
        filled = _impute_low_rank(points2d, train, rank, iterations)
        error = float((filled - points2d)[held].square().sum())
        if error < best_error:
            best, best_error = rank, error
    return best


def _metric_residuals(
    Q: torch.Tensor, a: torch.Tensor, b: torch.Tensor, jacobian: bool = False
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(2F,) the scale-invariant orthonormality residuals of the camera rows ``a Q``, ``b Q``:
    ``(|aQ|^2 - |bQ|^2, 2 aQ.bQ)`` per image over the root ``d`` of
    ``sum (|aQ|^2 + |bQ|^2)^2``; and, if asked, their (2F, 3r) Jacobian in ``Q`` (analytic)."""
    aq, bq = a @ Q, b @ Q
    na, nb, ab = (aq * aq).sum(-1), (bq * bq).sum(-1), (aq * bq).sum(-1)
    den = ((na + nb) ** 2).sum().clamp(min=torch.finfo(a.dtype).tiny).sqrt()
    raw = torch.cat([na - nb, 2 * ab])
    if not jacobian:
        return raw / den, None
    # d|aQ|^2 / dQ_jk = 2 a_j (aQ)_k, d(aQ.bQ) / dQ_jk = a_j (bQ)_k + b_j (aQ)_k
    dna = 2 * a[:, :, None] * aq[:, None, :]
    dnb = 2 * b[:, :, None] * bq[:, None, :]
    dab = a[:, :, None] * bq[:, None, :] + b[:, :, None] * aq[:, None, :]
    draw = torch.cat([dna - dnb, 2 * dab]).flatten(1)  # (2F, r * 3)
    dden = ((na + nb)[:, None, None] * (dna + dnb)).sum(0).flatten() / den  # (r * 3,)
    return raw / den, draw / den - raw[:, None] * dden[None, :] / den**2


def _metric_loss(Q: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return _metric_residuals(Q, a, b)[0].square().sum()


def _polish(Q: torch.Tensor, a: torch.Tensor, b: torch.Tensor, steps: int = 20) -> torch.Tensor:
    """Levenberg-Marquardt on the residual vector (L-BFGS on the squared loss stops at
    ``sqrt(eps)`` relative accuracy; this reaches rounding on exact data)."""
    damping = 1e-6
    eye = torch.eye(Q.numel(), dtype=Q.dtype, device=Q.device)
    loss = _metric_loss(Q, a, b)
    for _ in range(steps):
        r, J = _metric_residuals(Q, a, b, jacobian=True)
        JtJ = J.T @ J
        step = torch.linalg.solve(JtJ + damping * (JtJ.diagonal().mean() + 1) * eye, J.T @ r)
        candidate = Q - step.reshape(Q.shape)
        new = _metric_loss(candidate, a, b)
        if new < loss:
            Q, loss, damping = candidate, new, damping / 10
        else:
            damping *= 10
        if loss <= torch.finfo(Q.dtype).eps ** 2:
            break
    return Q


def _metric_upgrade(
    a: torch.Tensor, b: torch.Tensor, restarts: int, generator: torch.Generator
) -> list[torch.Tensor]:
    """The (r, 3) corrective matrices that make the camera rows orthonormal up to scale: the
    minimisers from every start whose squared residual is within 1% of the best, or below
    ``eps`` (an exact fit up to rounding)."""
    r = a.shape[1]
    found = []
    for attempt in range(restarts):
        if attempt == 0:
            start = torch.eye(r, 3, dtype=a.dtype, device=a.device)
        else:
            start = torch.randn(r, 3, generator=generator, dtype=a.dtype).to(a.device)
        Q = start.requires_grad_()
        opt = torch.optim.LBFGS(
            [Q],
            max_iter=500,
            line_search_fn="strong_wolfe",
            tolerance_grad=1e-12,
            tolerance_change=1e-15,
        )

        def closure(Q: torch.Tensor = Q, opt: torch.optim.LBFGS = opt) -> torch.Tensor:
            opt.zero_grad()
            loss = _metric_loss(Q, a, b)
            loss.backward()
            return loss

        with torch.enable_grad():
            opt.step(closure)
        Q = _polish(Q.detach(), a, b)
        found.append((float(_metric_loss(Q, a, b)), Q))
    best = min(loss for loss, _ in found)
    floor = torch.finfo(a.dtype).eps
    return [Q for loss, Q in found if loss <= 1.01 * best + floor]


def _rigid_shape(
    points2d: torch.Tensor,
    visibility: torch.Tensor,
    rows: torch.Tensor,
    translation: torch.Tensor,
) -> torch.Tensor:
    """(P, 3) the visibility-weighted least-squares shape for fixed cameras ``rows`` (F, 2, 3)
    (scale included) and translations; a relative ridge of ``eps`` keeps unseen points at 0."""
    residual = points2d - translation[:, None]
    normal = torch.einsum("fp,fai,faj->pij", visibility, rows, rows)
    rhs = torch.einsum("fp,fai,fpa->pi", visibility, rows, residual)
    eps = torch.finfo(points2d.dtype).eps
    ridge = eps * normal.diagonal(dim1=-2, dim2=-1).sum(-1).mean() + torch.finfo(normal.dtype).tiny
    eye = torch.eye(3, dtype=normal.dtype, device=normal.device)
    return torch.linalg.solve(normal + ridge * eye, rhs[..., None]).squeeze(-1)


def _frame_costs(points2d, visibility, rows, translation, shape) -> torch.Tensor:
    projected = shape @ rows.transpose(1, 2) + translation[:, None]
    return (visibility * ((points2d - projected) ** 2).sum(-1)).sum(-1)


def _rigid_from_rows(
    u: torch.Tensor, v: torch.Tensor, rows: torch.Tensor, translation: torch.Tensor
) -> RigidFactorization:
    """The rigid fit for (F, 2, 3) upgraded camera rows: nearest scaled rotations, each
    image's sign of the rows chosen for the smaller error, least-squares shape, normalised."""
    rotation, scale = affine_to_weak_perspective(rows)
    flip = torch.tensor([-1.0, -1.0, 1.0], dtype=u.dtype, device=u.device)[:, None]
    for _ in range(10):
        rows = scale[:, None, None] * rotation[:, :2]
        shape = _rigid_shape(u, v, rows, translation)
        kept = _frame_costs(u, v, rows, translation, shape)
        flipped = _frame_costs(u, v, -rows, translation, shape)
        better = flipped < kept * (1 - 1e3 * torch.finfo(u.dtype).eps)
        if not bool(better.any()):
            break
        rotation = torch.where(better[:, None, None], flip * rotation, rotation)
    rows = scale[:, None, None] * rotation[:, :2]
    shape = _rigid_shape(u, v, rows, translation)
    template, rms = _normalize_shape(shape)
    # the translation absorbs the mean that the normalisation removes, the scale its size
    translation = translation + rows @ shape.mean(0)
    scale = scale * rms
    cost = _frame_costs(u, v, scale[:, None, None] * rotation[:, :2], translation, template)
    return RigidFactorization(template, rotation, translation, scale, cost)


def rigid_factorization(
    points2d: torch.Tensor,
    visibility: torch.Tensor | None = None,
    *,
    rank: int = 3,
    restarts: int = 4,
    imputation_iters: int = 200,
    generator: torch.Generator | None = None,
) -> RigidFactorization:
    r"""A rigid shape and weak-perspective cameras from 2D tracks, by factorisation.

    The centred measurement matrix :math:`W` (2F x P, the rows of image :math:`f` are
    :math:`2f, 2f+1`) is factorised at rank :math:`r`, :math:`W \approx M S`, and the camera
    rows are upgraded to scaled rotations by the corrective matrix :math:`Q` (r x 3) that
    minimises the scale-invariant orthonormality residual

    .. math::
        \frac{\sum_f (\|a_f Q\|^2 - \|b_f Q\|^2)^2 + 4\,(a_f Q \cdot b_f Q)^2}
        {\sum_f (\|a_f Q\|^2 + \|b_f Q\|^2)^2}

    (:math:`a_f, b_f` the rows of :math:`M` for image :math:`f`), by L-BFGS from ``restarts``
    starts, each polished by Levenberg-Marquardt with the analytic Jacobian. With ``rank=3``
    this is Tomasi-Kanade with the metric upgrade. A larger rank keeps the cameras right when
    the shape deforms: at rank :math:`3(K+1)` (a template and K modes) :math:`M Q` is a
    corrective triplet of the non-rigid factorisation (Xiao & Kanade 2004; Dai, Li & He 2012),
    whose rows are each frame's rotation times a mixture of its coefficients. The nearest scaled
    rotation to each image's rows gives :math:`(R_f, s_f)`; the sign of each image's rows (which
    a coefficient may flip) is then chosen for the smaller reprojection error, and the rigid
    shape is the visibility-weighted least-squares solution for these cameras. Of the starts
    whose residual is within 1% of the best (or exact to rounding), the one whose rigid fit has
    the smallest reprojection error is kept: on exact low-rank data every mixture of the
    triplets is an exact minimiser, and one whose coefficient nearly vanishes in some frames
    gives those frames unreliable cameras.

    Missing or down-weighted entries are filled first by EM for weighted low-rank
    approximation: alternate a truncated SVD of the filled, centred matrix with refilling
    the entries of visibility :math:`< 1` from it. The truncation rank is the one (from 3 to
    :math:`r` in steps of 3) whose fill best predicts 10 % of the visible entries held out
    (drawn from ``generator``): with occlusion bursts a fill at a high rank is far off.

    Args:
        points2d: (F, P, 2) image points (F images, P points). Entries with visibility 0 may
            hold anything, NaN included.
        visibility: (F, P) weights in [0, 1], or None for all ones.
        rank: the factorisation rank :math:`r`, from 3 to ``min(2F, P - 1)``.
        restarts: starts of the metric upgrade (the first is the leading triplet, the others
            random from ``generator``).
        imputation_iters: the most EM rounds for missing entries.
        generator: the random generator of the restarts (CPU); None uses one seeded with 0,
            so the result is deterministic either way.

    Returns:
        The :class:`RigidFactorization`; the template has zero mean and unit RMS radius, the
        scales carry the units of the points.

    Raises:
        ShapeError: ``points2d`` is not (F, P, 2) or ``visibility`` not (F, P).
        TypeError: a non-tensor, a non-floating dtype, or mixed dtypes or devices.
        ValueError: ``rank`` out of range, or non-finite visible points or visibilities
            outside [0, 1].

    Note:
        On noise-free views of a rigid shape with ``rank=3`` (and at least two distinct
        views of 4 non-coplanar points) the result is exact up to a global rotation and
        reflection. A point visible in no image is undetermined: it is placed at the origin
        (the relative ridge of ``eps`` on its normal equations); an image with no visible
        points gets an arbitrary rotation and a cost of 0.

    Example:
        >>> from ttp.geometry import WeakPerspectiveCamera, random_rotation
        >>> g = torch.Generator().manual_seed(0)
        >>> shape = torch.randn(10, 3, generator=g, dtype=torch.float64)
        >>> R = random_rotation(6, generator=g, dtype=torch.float64)
        >>> cam = WeakPerspectiveCamera(R, torch.zeros(6, 2, dtype=torch.float64),
        ...                             torch.ones(6, dtype=torch.float64))
        >>> fit = rigid_factorization(cam.project(shape.expand(6, 10, 3)))
        >>> fit.template.shape, bool(fit.cost.max() < 1e-20)
        (torch.Size([10, 3]), True)
    """
    points2d, visibility = _check_points(points2d, visibility)
    frames, n = visibility.shape
    limit = min(2 * frames, n - 1)
    if isinstance(rank, bool) or not isinstance(rank, int) or not 3 <= rank <= limit:
        raise ValueError(
            f"rank: expected an int from 3 to min(2F, P - 1) = {limit} (F={frames}, P={n}), "
            f"got {rank!r}"
        )
    restarts = _positive_int(restarts, "restarts")
    imputation_iters = _positive_int(imputation_iters, "imputation_iters")
    _check_values(points2d, visibility)
    if generator is None:
        generator = torch.Generator().manual_seed(0)

    with torch.no_grad():
        u = _masked(points2d.detach(), visibility.detach())
        v = visibility.detach()
        # with missing entries, a fill at the factorisation's rank can be far worse than a
        # lower rank's (occlusion bursts): the fill's rank is the one that best predicts
        # held-out visible entries
        if bool((v < 1).any()):
            fill_rank = _held_out_rank(u, v, rank, imputation_iters, generator)
        else:
            fill_rank = rank
        filled = _impute_low_rank(u, v, fill_rank, imputation_iters)
        translation = filled.mean(1)
        matrix = (filled - translation[:, None]).transpose(1, 2).reshape(2 * frames, n)
        U, S, _ = torch.linalg.svd(matrix, full_matrices=False)
        M = U[:, :rank] * S[:rank].sqrt()
        best = None
        for Q in _metric_upgrade(M[0::2], M[1::2], restarts, generator):
            rows = torch.stack([M[0::2] @ Q, M[1::2] @ Q], 1)  # (F, 2, 3)
            fit = _rigid_from_rows(u, v, rows, translation)
            if best is None or float(fit.cost.sum()) < float(best.cost.sum()):
                best = fit
    return best
