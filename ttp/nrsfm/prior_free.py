r"""Shapes for fixed cameras by nuclear-norm minimisation (Dai, Li & He's prior-free method).

With each frame's weak-perspective camera known, a visible track fixes its point up to the
depth along the camera's axis: :math:`X_{fi} = R_f^\top [\,(u_{fi} - t_f) / s_f;\ 0\,] + z_{fi}\,
r_{f3}`. Of all depths, the method takes those whose shapes are the most compact as a set,
minimising the nuclear norm of the :math:`F \times 3P` matrix :math:`S^\sharp` whose row
:math:`f` is frame :math:`f`'s shape (Dai, Li & He, *A Simple Prior-free Method for Non-Rigid
Structure-from-Motion Factorization*, CVPR 2012, the "BMM" of the benchmark tables). The
nuclear norm is the convex surrogate of the rank, so no number of modes is chosen.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ttp.geometry.validation import check_tensor

from ._checks import _check_points, _check_values, _masked, _positive_int

__all__ = ["PriorFreeShapes", "prior_free_shapes"]


@dataclass(frozen=True)
class PriorFreeShapes:
    r"""The output of :func:`prior_free_shapes`.

    Attributes:
        shapes: (F, P, 3) each frame's shape in the object frame, in the units of the points
            (the camera's scale applied, each frame's centroid removed).
        shapes_camera: (F, P, 3) the same shapes in the camera frame: x and y are the image
            points (exactly, where visible), z the depth :math:`s\,(R X)_z`.
        rank: the rank of the low-rank estimate at the end (singular values above the
            threshold).
        iterations: the ADMM iterations run.
        converged: whether the constraint residual fell below the tolerance.
    """

    shapes: torch.Tensor
    shapes_camera: torch.Tensor
    rank: int
    iterations: int
    converged: bool


def prior_free_shapes(
    points2d: torch.Tensor,
    rotation: torch.Tensor,
    scale: torch.Tensor,
    translation: torch.Tensor,
    visibility: torch.Tensor | None = None,
    *,
    iterations: int = 500,
    rho: float = 1.2,
    tol: float = 1e-9,
) -> PriorFreeShapes:
    r"""Each frame's 3D shape for given cameras, the one of least nuclear norm over the frames.

    Solves :math:`\min \|S^\sharp\|_*` over the shapes that project exactly onto the visible
    points, :math:`s_f (R_f X_{fi})_{xy} + t_f = u_{fi}`, by ADMM on the split
    :math:`L = S^\sharp`: singular-value thresholding of :math:`S^\sharp - \Lambda/\mu` for
    :math:`L`, then the closed-form depths (a missing point takes its three coordinates from
    :math:`L + \Lambda/\mu`), then the multiplier step, with :math:`\mu` growing by ``rho``
    per iteration from :math:`1 / \|S^\sharp_0\|_2` (the flat shapes' spectral norm). The
    shapes are solved in the units of :math:`(u - t) / s` and scaled back.

    Args:
        points2d: (F, P, 2) image points; entries with visibility 0 may hold anything.
        rotation: (F, 3, 3) object-to-camera rotations (e.g. from :func:`rigid_factorization`).
        scale: (F,) positive camera scales.
        translation: (F, 2) camera translations, in the units of the points.
        visibility: (F, P) weights in [0, 1] or None for all ones; an entry with a weight
            above 0 is a constraint (the weight's size is not used).
        iterations: the most ADMM iterations.
        rho: the growth factor of the penalty :math:`\mu` (> 1; larger converges in fewer
            iterations to a less exact minimiser).
        tol: the stopping tolerance on the largest constraint residual, relative to the
            flat shapes' RMS size.

    Returns:
        :class:`PriorFreeShapes`.

    Raises:
        ShapeError: a tensor of the wrong shape.
        TypeError: a non-tensor, a non-floating dtype, or mixed dtypes or devices.
        ValueError: a bad option, non-finite visible points, a non-positive scale.

    Example:
        >>> from ttp.geometry import random_rotation
        >>> g = torch.Generator().manual_seed(0)
        >>> kw = {"generator": g, "dtype": torch.float64}
        >>> shape = torch.randn(10, 3, **kw)
        >>> R = random_rotation(30, **kw)
        >>> u = (shape @ R.transpose(1, 2))[..., :2]
        >>> one, zero = torch.ones(30, dtype=torch.float64), torch.zeros(30, 2, dtype=torch.float64)
        >>> out = prior_free_shapes(u, R, one, zero)
        >>> out.rank, out.converged  # a rigid shape: rank 1
        (1, True)
        >>> torch.allclose(out.shapes_camera[..., :2], u)  # x, y are the points
        True
    """
    points2d, visibility = _check_points(points2d, visibility)
    sizes = check_tensor(points2d, "points2d", ("F", "P", 2))
    for value, name, shape in (
        (rotation, "rotation", ("F", 3, 3)),
        (scale, "scale", ("F",)),
        (translation, "translation", ("F", 2)),
    ):
        check_tensor(value, name, shape, sizes=sizes)
        if value.dtype != points2d.dtype or value.device != points2d.device:
            raise TypeError(
                f"{name}: expected dtype {points2d.dtype} on {points2d.device} like points2d, "
                f"got {value.dtype} on {value.device}"
            )
    iterations = _positive_int(iterations, "iterations")
    if isinstance(rho, bool) or not isinstance(rho, (int, float)) or not rho > 1:
        raise ValueError(f"rho: expected a float > 1, got {rho!r}")
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not tol > 0:
        raise ValueError(f"tol: expected a positive float, got {tol!r}")
    _check_values(points2d, visibility)
    if not bool(torch.isfinite(scale).all() & (scale > 0).all()):
        raise ValueError("scale: expected positive finite values")
    if not bool(torch.isfinite(rotation).all() & torch.isfinite(translation).all()):
        raise ValueError("rotation, translation: expected finite values")

    frames, n = sizes["F"], sizes["P"]
    with torch.no_grad():
        seen = (visibility > 0)[..., None]  # (F, P, 1)
        u = _masked(points2d, visibility)
        lifted = ((u - translation[:, None]) / scale[:, None, None]) @ rotation[:, :2]
        lifted = torch.where(seen, lifted, torch.zeros_like(lifted))  # (F, P, 3), depth 0
        axis = rotation[:, 2][:, None, :]  # (F, 1, 3) each frame's depth direction

        def feasible(target: torch.Tensor) -> torch.Tensor:
            """The constrained shapes nearest to ``target``: its depth for a visible point,
            all of it for a missing one."""
            depth = ((target - lifted) * axis).sum(-1, keepdim=True)
            return torch.where(seen, lifted + depth * axis, target)

        shapes = lifted
        size = lifted.reshape(frames, 3 * n).norm() / (frames * n) ** 0.5
        size = size.clamp(min=torch.finfo(u.dtype).tiny)
        mu = 1.0 / float(
            torch.linalg.matrix_norm(lifted.reshape(frames, 3 * n), ord=2).clamp(
                min=torch.finfo(u.dtype).tiny
            )
        )
        multiplier = torch.zeros_like(lifted)
        converged, rank, done = False, 0, 0
        while done < iterations:
            done += 1
            target = (shapes - multiplier / mu).reshape(frames, 3 * n)
            U, sv, Vh = torch.linalg.svd(target, full_matrices=False)
            kept = (sv - 1.0 / mu).clamp(min=0)
            rank = int((kept > 0).sum())
            low = ((U * kept) @ Vh).reshape(frames, n, 3)
            shapes = feasible(low + multiplier / mu)
            gap = low - shapes
            multiplier = multiplier + mu * gap
            mu *= rho
            if float(gap.abs().max()) <= tol * float(size):
                converged = True
                break
        scaled = scale[:, None, None] * shapes
        camera = scaled @ rotation.transpose(1, 2)
        camera = torch.cat([camera[..., :2] + translation[:, None], camera[..., 2:]], -1)
        scaled = scaled - scaled.mean(1, keepdim=True)
        return PriorFreeShapes(scaled, camera, rank, done, converged)
