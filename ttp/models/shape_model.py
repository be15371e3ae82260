r"""A deformable shape model learned from 2D points through :class:`~ttp.solvers.PoseDeformSolver`.

The model is a template :math:`T` ``(P, 3)`` and a basis of :math:`K` modes :math:`B`
``(K, P, 3)``; every image (frame, instance) :math:`f` sees the shape
:math:`X_f = T + \sum_k c_{fk} B_k` through its own weak-perspective camera,
:math:`u_{fi} = s_f (R_f X_{fi})_{xy} + t_f`. Camera and coefficients are not parameters: they
are solved per image by :class:`~ttp.solvers.PoseDeformSolver` inside the forward pass, and
template and basis are learned by gradient descent on the solved cost, the gradients coming
through the solver's implicit backward.

- :func:`rigid_factorization`: the initial template and cameras, by factorisation with missing
  data.
- :class:`DeformableShapeModel`: template and basis as parameters, with the gauge fixed, and
  ``solve(points2d, visibility)``.
- :func:`fit_shape_model`: learns template and basis for a set of 2D tracks or keypoints.
- :func:`object_frame_shapes` and :func:`camera_frame_shapes`: the reconstruction of a solve
  in the units of the image points.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch
from torch import nn

from ttp.geometry import affine_to_weak_perspective
from ttp.geometry.validation import ShapeError, check_choice, check_tensor
from ttp.solvers import PoseDeformSolver, SolverOutput

__all__ = [
    "DeformableShapeModel",
    "FitHistory",
    "RigidFactorization",
    "camera_frame_shapes",
    "fit_shape_model",
    "object_frame_shapes",
    "rigid_factorization",
]

SCHEDULES = ("incremental", "joint")
INITS = ("rigid", "factorization")
OPTIMIZERS = ("lbfgs", "adam")


# ---------------------------------------------------------------------------------------------
# input checks


def _check_points(points2d: object, visibility: object | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Check ``points2d`` (F, P, 2) and ``visibility`` (F, P); return visibility (ones if None)."""
    sizes = check_tensor(points2d, "points2d", ("F", "P", 2))
    if visibility is None:
        return points2d, points2d.new_ones(sizes["F"], sizes["P"])
    check_tensor(visibility, "visibility", ("F", "P"), sizes=sizes)
    if visibility.dtype != points2d.dtype or visibility.device != points2d.device:
        raise TypeError(
            f"visibility: expected dtype {points2d.dtype} on {points2d.device} like points2d, "
            f"got {visibility.dtype} on {visibility.device}"
        )
    return points2d, visibility


def _check_values(points2d: torch.Tensor, visibility: torch.Tensor) -> None:
    """Value checks at the (non-hot-path) fitting entries: finite visible points, v in [0, 1].
    Points with visibility 0 may hold anything (NaN included): they are never read."""
    if not bool(torch.isfinite(visibility).all()):
        raise ValueError("visibility: expected finite values, got NaN or Inf")
    if bool(((visibility < 0) | (visibility > 1)).any()):
        raise ValueError("visibility: expected values in [0, 1]")
    seen = visibility > 0
    if not bool(torch.isfinite(points2d[seen]).all()):
        raise ValueError("points2d: expected finite values where visibility > 0, got NaN or Inf")


def _positive_int(value: object, name: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")
    return value


def _masked(points2d: torch.Tensor, visibility: torch.Tensor) -> torch.Tensor:
    """``points2d`` with the invisible entries replaced by 0 (they may be garbage or NaN)."""
    return torch.where(visibility[..., None] > 0, points2d, torch.zeros_like(points2d))


def _spread(points2d: torch.Tensor, visibility: torch.Tensor) -> torch.Tensor:
    """(F,) ``sum_i v_i |u_i - mean_v(u)|^2`` per image."""
    total = visibility.sum(-1).clamp(min=torch.finfo(points2d.dtype).tiny)
    mean = (visibility[..., None] * points2d).sum(1) / total[:, None]
    return (visibility * ((points2d - mean[:, None]) ** 2).sum(-1)).sum(-1)


# ---------------------------------------------------------------------------------------------
# shape helpers


def _normalize_shape(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(P, 3) zero mean, unit RMS radius, and the RMS radius it was divided by (a 0-d tensor)."""
    centred = points - points.mean(0)
    rms = (centred * centred).sum(-1).mean().sqrt()
    rms = rms.clamp(min=torch.finfo(points.dtype).tiny)
    return centred / rms, rms


def _rigid_gauge(template: torch.Tensor) -> torch.Tensor:
    """(4, 3P) the deformations a camera can absorb to first order: scaling the template and
    its infinitesimal rotations about x, y and z (translations are removed by centring)."""
    n = template.shape[0]
    axes = torch.eye(3, dtype=template.dtype, device=template.device)
    rotations = [torch.linalg.cross(axes[a].expand(n, 3), template, dim=-1) for a in range(3)]
    return torch.stack([template, *rotations]).reshape(4, 3 * n)


def _project_out(modes: torch.Tensor, gauge: torch.Tensor) -> torch.Tensor:
    """(K, 3P) ``modes`` minus their least-squares component in the span of ``gauge``
    (a ridge of ``eps`` times the Gram matrix' trace keeps a rank-deficient gauge, e.g. a
    collinear template, solvable)."""
    gram = gauge @ gauge.T
    ridge = torch.finfo(gram.dtype).eps * gram.diagonal().sum() + torch.finfo(gram.dtype).tiny
    eye = torch.eye(gram.shape[0], dtype=gram.dtype, device=gram.device)
    weights = torch.linalg.solve(gram + ridge * eye, gauge @ modes.T)  # (4, K)
    return modes - weights.T @ gauge


def _normalized_basis(basis: torch.Tensor, template: torch.Tensor, gauge_fix: bool) -> torch.Tensor:
    """(K, P, 3) the basis centred, without its rigid-gauge part (if asked), unit RMS per mode."""
    k, n = basis.shape[0], basis.shape[1]
    if k == 0:
        return basis
    modes = (basis - basis.mean(1, keepdim=True)).reshape(k, 3 * n)
    if gauge_fix:
        modes = _project_out(modes, _rigid_gauge(template))
    rms = (modes * modes).sum(-1, keepdim=True).div(n).sqrt()
    modes = modes / rms.clamp(min=torch.finfo(basis.dtype).tiny)
    return modes.reshape(k, n, 3)


def object_frame_shapes(output: SolverOutput) -> torch.Tensor:
    r"""(B, N, 3) each image's solved shape in the object frame, in the units of the image
    points: :math:`s\,(X - \bar X)`, the scale applied and the centroid (over all N points)
    removed.

    Args:
        output: a :class:`~ttp.solvers.SolverOutput`.

    Returns:
        (B, N, 3) the scaled, centred shapes :math:`s_b (X_{bi} - \bar X_b)`.

    Example:
        >>> out = PoseDeformSolver()(torch.rand(2, 6, 2), torch.randn(6, 3))
        >>> object_frame_shapes(out).shape
        torch.Size([2, 6, 3])
    """
    if not isinstance(output, SolverOutput):
        raise TypeError(f"output: expected a SolverOutput, got {type(output).__name__}")
    verts = output.vertices - output.vertices.mean(1, keepdim=True)
    return output.scale[:, None, None] * verts


def camera_frame_shapes(output: SolverOutput) -> torch.Tensor:
    r"""(B, N, 3) each image's solved shape in the camera frame: x, y the projections
    :math:`s\,(R X)_{xy} + t` (the image points up to the residual), z the depth
    :math:`s\,(R X)_z` of the weak-perspective camera (:doc:`/conventions`).

    Args:
        output: a :class:`~ttp.solvers.SolverOutput`.

    Returns:
        (B, N, 3) image x, image y and depth of every point.

    Example:
        >>> out = PoseDeformSolver()(torch.rand(2, 6, 2), torch.randn(6, 3))
        >>> cam = camera_frame_shapes(out)
        >>> torch.equal(cam[..., :2], out.projected)
        True
    """
    if not isinstance(output, SolverOutput):
        raise TypeError(f"output: expected a SolverOutput, got {type(output).__name__}")
    depth = output.camera.depth(output.vertices)
    return torch.cat([output.projected, depth[..., None]], -1)


# ---------------------------------------------------------------------------------------------
# rigid factorisation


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
    approximation: alternate a rank-:math:`r` SVD of the filled, centred matrix with refilling
    the entries of visibility :math:`< 1` from it.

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
        filled = _impute_low_rank(u, v, rank, imputation_iters)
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


# ---------------------------------------------------------------------------------------------
# the model


class DeformableShapeModel(nn.Module):
    r"""A template and a deformation basis whose cameras and coefficients are solved per image.

    Holds the parameters ``template`` ``(P, 3)`` and ``basis`` ``(K, P, 3)`` and a
    :class:`~ttp.solvers.PoseDeformSolver`; :meth:`solve` gives every image its
    weak-perspective camera and coefficients for the *normalised* template and basis, which are
    differentiable in the parameters:

    - :meth:`normalized_template`: the template centred and scaled to unit RMS radius (its
      scale and position are the camera's: :math:`s` and :math:`t` absorb them);
    - :meth:`normalized_basis`: every mode centred (a translation is invisible or absorbed by
      :math:`t`), with its least-squares component along the camera's first-order gauge
      removed when ``gauge_fix`` (the template itself, which a change of :math:`s` mimics, and
      its infinitesimal rotations :math:`e_a \times T`, which a change of :math:`R` mimics), and
      scaled to unit RMS.

    This fixes the gauge of the objective: without the unit norm, the ridge
    :math:`\gamma \|c\|^2` could be made arbitrarily small by growing the basis and shrinking
    the coefficients; with it, a coefficient is the mode's amplitude relative to the template
    (:math:`c_k = 0.1` moves the points by 10% of the template's RMS radius) and ``gamma`` has a
    fixed meaning. Without the rigid-gauge projection, modes drift into small rotations that the
    cameras undo, and each image's shape turns in the object frame.

    Args:
        template: (P, 3) initial template (any position and scale).
        basis: (K, P, 3) initial basis, or None for a rigid model (K = 0).
        solver: the per-image solver; default ``PoseDeformSolver(gamma=1e-2)``. Its ``gamma``
            weighs the unit-RMS coefficients against the squared reprojection error, in the
            squared units of the points.
        gauge_fix: remove the rigid gauge from the basis (see above).

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> model = DeformableShapeModel(torch.randn(20, 3, generator=g),
        ...                              torch.randn(2, 20, 3, generator=g))
        >>> out = model.solve(torch.rand(5, 20, 2, generator=g))
        >>> out.coefficients.shape, model.normalized_basis().pow(2).sum(-1).mean(-1)
        (torch.Size([5, 2]), tensor([1.0000, 1.0000], grad_fn=<MeanBackward1>))
    """

    def __init__(
        self,
        template: torch.Tensor,
        basis: torch.Tensor | None = None,
        solver: PoseDeformSolver | None = None,
        gauge_fix: bool = True,
    ) -> None:
        super().__init__()
        sizes = check_tensor(template, "template", ("P", 3))
        if sizes["P"] < 4:
            raise ShapeError(
                f"template: expected shape (P, 3) with P >= 4, got {tuple(template.shape)}"
            )
        if basis is None:
            basis = template.new_zeros(0, sizes["P"], 3)
        check_tensor(basis, "basis", ("K", "P", 3), sizes=sizes)
        if basis.dtype != template.dtype or basis.device != template.device:
            raise TypeError(
                f"basis: expected dtype {template.dtype} on {template.device} like template, "
                f"got {basis.dtype} on {basis.device}"
            )
        if solver is not None and not isinstance(solver, PoseDeformSolver):
            raise TypeError(f"solver: expected a PoseDeformSolver, got {type(solver).__name__}")
        self.template = nn.Parameter(template.detach().clone(memory_format=torch.contiguous_format))
        self.basis = nn.Parameter(basis.detach().clone(memory_format=torch.contiguous_format))
        self.solver = PoseDeformSolver(gamma=1e-2) if solver is None else solver
        self.gauge_fix = bool(gauge_fix)

    @property
    def num_points(self) -> int:
        """P, the number of points."""
        return self.template.shape[0]

    @property
    def num_modes(self) -> int:
        """K, the number of deformation modes."""
        return self.basis.shape[0]

    def normalized_template(self) -> torch.Tensor:
        """(P, 3) the template with zero mean and unit RMS radius (what the solver sees)."""
        return _normalize_shape(self.template)[0]

    def normalized_basis(self) -> torch.Tensor:
        """(K, P, 3) the basis centred, without its rigid-gauge part, unit RMS per mode.

        Note:
            A mode that is (numerically) all gauge, or all zero, keeps its tiny remainder
            scaled by at most ``1 / tiny`` of the dtype, never NaN; the solver then sees an
            arbitrary direction for it.
        """
        return _normalized_basis(self.basis, self.normalized_template(), self.gauge_fix)

    def solve(self, points2d: torch.Tensor, visibility: torch.Tensor | None = None) -> SolverOutput:
        """Solve every image's camera and coefficients (differentiable in the parameters).

        Args:
            points2d: (B, P, 2) image points; entries with visibility 0 may hold anything (NaN
                included): they are replaced by 0 before the solve, so they receive no gradient.
            visibility: (B, P) weights in [0, 1], or None for all ones.

        Returns:
            The solver's :class:`~ttp.solvers.SolverOutput` for the normalised template
            and basis.
        """
        if visibility is not None:
            points2d, visibility = _check_points(points2d, visibility)
            points2d = _masked(points2d, visibility)
        basis = self.normalized_basis() if self.num_modes else None
        return self.solver(points2d, self.normalized_template(), basis, visibility)

    def forward(
        self, points2d: torch.Tensor, visibility: torch.Tensor | None = None
    ) -> SolverOutput:
        """The same as :meth:`solve`."""
        return self.solve(points2d, visibility)

    def add_modes(self, modes: torch.Tensor) -> None:
        """Append modes to the basis (a new ``basis`` parameter: rebuild any optimiser).

        Args:
            modes: (M, P, 3) new modes (any scale; they are normalised like the others).
        """
        check_tensor(modes, "modes", (None, self.num_points, 3))
        self.basis = nn.Parameter(torch.cat([self.basis.detach(), modes.detach().to(self.basis)]))


# ---------------------------------------------------------------------------------------------
# fitting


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
        init: ``"rigid"`` or ``"factorization"``.
        schedule: ``"incremental"`` or ``"joint"`` (with ``init="rigid"``).
        camera_prior: :math:`\beta \ge 0`, the weight of the rotation prior.
        optimizer: ``"lbfgs"`` or ``"adam"``.
        lr: the learning rate of Adam (L-BFGS takes unit steps with a line search).
        max_solver_iters: the most Newton iterations of each solve.
        gauge_fix: remove the rigid gauge from the basis (see :class:`DeformableShapeModel`);
            None: True with ``init="rigid"``, False with ``init="factorization"`` (whose
            fixed cameras already set the gauge, and whose modes' gauge part is real motion).
        generator: the random generator of the factorisation's restarts (CPU); None uses one
            seeded with 0. The fit is deterministic for given inputs and generator state.
        progress: show a tqdm progress bar.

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
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not gamma >= 0:
        raise ValueError(f"gamma: expected a non-negative float, got {gamma!r}")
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
        gauge_fix = init == "rigid"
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

        def loss_fn() -> torch.Tensor:
            out = model.solve(u, v)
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
