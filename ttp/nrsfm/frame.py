r"""The object frame of a reconstruction: the frame in which most points move least.

A monocular reconstruction fixes every frame's shape only up to a rotation of its own (the
camera can absorb it), so the frame in which the shapes are reported is a convention. The
least-squares one (each frame rotated onto the mean shape, generalised Procrustes) lets the
few points that move most, an arm raised to drink, tilt every frame; :func:`robust_object_frame`
rotates each frame onto the mean shape by iteratively reweighted Procrustes with Huber weights,
so that the frame follows the points that stay put.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ttp.geometry import nearest_rotation
from ttp.geometry.validation import ShapeError, check_tensor, check_values

__all__ = ["ObjectFrame", "robust_object_frame"]


class ObjectFrame(NamedTuple):
    """The output of :func:`robust_object_frame`.

    Attributes:
        shapes: (F, P, 3) every frame's shape in the object frame, its centroid removed.
        rotation: (F, 3, 3) the rotation of each frame into it: ``shapes[f]`` is the centred
            input ``X_f`` rotated, ``(X_f - mean(X_f)) @ rotation[f].mT``.
        weights: (F, P) the final Huber weights, in (0, 1]: 1 for the points within the
            median residual of the mean shape, which set the frame.
        rounds: the reweighting rounds run.
    """

    shapes: torch.Tensor
    rotation: torch.Tensor
    weights: torch.Tensor
    rounds: int


def robust_object_frame(shapes: torch.Tensor, *, max_rounds: int = 30) -> ObjectFrame:
    r"""Rotate every frame onto the sequence's mean shape by robust Procrustes.

    Each round solves, per frame :math:`f`, the weighted orthogonal Procrustes problem
    :math:`\min_{Q_f \in SO(3)} \sum_p w_{fp} \| Q_f (x_{fp} - \bar x_f) - (m_p - \bar m_f) \|^2`
    (weighted centroids :math:`\bar x_f`, :math:`\bar m_f`), then updates the mean shape
    :math:`m` as the weighted mean of the rotated frames and the Huber weights
    :math:`w_{fp} = \min(1, c / r_{fp})` of the residuals :math:`r_{fp}` to it, with
    :math:`c` their median: points farther from the mean than half of all points count less
    the farther they are. The first round has unit weights and frame 0 as the mean. It stops
    when no weight moves by more than ``1e-6`` or after ``max_rounds``.

    On the Akhter et al. NR-SfM sequences this frame is nearer the benchmark's world frame than
    the least-squares one on four of the five (the NR-SfM page of the docs);
    :func:`~ttp.nrsfm.fit` reports its shapes in it.

    Args:
        shapes: (F, P, 3) shapes, one per frame, P >= 3 (finite).
        max_rounds: the most reweighting rounds.

    Returns:
        :class:`ObjectFrame`.

    Raises:
        ShapeError: ``shapes`` is not (F, P, 3) with P >= 3.
        TypeError: not a floating tensor.
        ValueError: non-finite shapes, or ``max_rounds`` not a positive int.

    Example:
        >>> from ttp.geometry import random_rotation
        >>> g = torch.Generator().manual_seed(0)
        >>> rigid = torch.randn(20, 3, generator=g, dtype=torch.float64)
        >>> frames = rigid @ random_rotation(5, generator=g, dtype=torch.float64).mT
        >>> frames[:, 0] += 3.0  # one point moves a lot in every frame
        >>> frame = robust_object_frame(frames)
        >>> rest = frame.shapes[:, 1:] - frame.shapes[:, 1:].mean(1, keepdim=True)
        >>> bool((rest - rest[0]).abs().max() < 1e-6), bool(frame.weights[:, 0].max() < 1e-6)
        (True, True)
    """
    check_tensor(shapes, "shapes", ("F", "P", 3))
    if shapes.shape[1] < 3:
        raise ShapeError(f"shapes: expected at least 3 points (P >= 3), got {shapes.shape[1]}")
    check_values(shapes, "shapes")
    if isinstance(max_rounds, bool) or not isinstance(max_rounds, int) or max_rounds < 1:
        raise ValueError(f"max_rounds: expected a positive int, got {max_rounds!r}")
    centred = shapes - shapes.mean(1, keepdim=True)
    tiny = torch.finfo(shapes.dtype).tiny
    scale = centred.square().sum(-1).mean().sqrt()
    weights = torch.ones(shapes.shape[:2], dtype=shapes.dtype, device=shapes.device)
    mean = centred[0]
    rounds = 0
    for rounds in range(1, max_rounds + 1):  # noqa: B007 (the count is returned)
        w = weights[..., None]
        total = w.sum(1, keepdim=True)
        moved = centred - (w * centred).sum(1, keepdim=True) / total
        rotation = nearest_rotation((w * mean).mT @ moved)  # Q_f x ~ m, (F, 3, 3)
        aligned = moved @ rotation.mT + (w * mean).sum(1, keepdim=True) / total
        mean = (w * aligned).sum(0) / w.sum(0)
        mean = mean - mean.mean(0)
        residual = (aligned - mean).norm(dim=-1)
        cutoff = residual.median()
        if not cutoff > 1e3 * torch.finfo(shapes.dtype).eps * scale + tiny:
            break  # rigid to rounding: the least-squares frame is the frame
        new = cutoff / residual.clamp(min=cutoff)
        converged = bool((new - weights).abs().max() <= 1e-6)
        weights = new
        if converged:
            break
    return ObjectFrame(centred @ rotation.mT, rotation, weights, rounds)
