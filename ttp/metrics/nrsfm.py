r"""The NR-SfM benchmark error e3D (Akhter et al. 2008/2011; Dai, Li & He, CVPR 2012).

Sequences of the benchmark store shapes as matrices with three rows per frame (``3F x P``)
and image tracks with two (``2F x P``); :func:`stack_frames` turns those into this library's
``(F, P, 3)`` / ``(F, P, 2)`` point rows and :func:`unstack_frames` back.
"""

from __future__ import annotations

import torch

from ttp.geometry import ShapeError, check_tensor, check_values, nearest_rotation

__all__ = ["nrsfm_error", "stack_frames", "unstack_frames"]


def stack_frames(matrix: torch.Tensor, dim: int) -> torch.Tensor:
    r"""Per-frame point rows from the NR-SfM matrix layout (``dim`` rows per frame).

    Row ``dim * f + k`` of the matrix holds coordinate ``k`` of every point in frame ``f``
    (the layout of ``S`` and ``W`` in the Akhter et al. sequences), so

    .. math::
        \text{out}[f, p, k] = \text{matrix}[\,\text{dim}\cdot f + k,\; p\,] .

    Args:
        matrix: (dim * F, P) the stacked coordinates, ``dim`` consecutive rows per frame.
        dim: the coordinates per point: 3 for shapes, 2 for image tracks.

    Returns:
        (F, P, dim) points, one row per point.

    Raises:
        ShapeError: ``matrix`` is not 2-D or its row count is not a multiple of ``dim``.

    Example:
        >>> W = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]])  # 2 frames
        >>> stack_frames(W, 2)[1]
        tensor([[5., 7.],
                [6., 8.]])
    """
    if not isinstance(dim, int) or isinstance(dim, bool) or dim < 1:
        raise ValueError(f"dim: expected a positive int, got {dim!r}")
    check_tensor(matrix, "matrix", (None, None))
    rows, points = matrix.shape
    if rows % dim:
        raise ShapeError(
            f"matrix: expected a row count that is a multiple of dim={dim}, got shape "
            f"{tuple(matrix.shape)}"
        )
    return matrix.reshape(rows // dim, dim, points).transpose(1, 2)


def unstack_frames(points: torch.Tensor) -> torch.Tensor:
    r"""The NR-SfM matrix layout from per-frame point rows; the inverse of :func:`stack_frames`.

    Args:
        points: (F, P, D) points, one row per point.

    Returns:
        (D * F, P) the stacked coordinates, ``D`` consecutive rows per frame.

    Example:
        >>> S = torch.arange(12.0).reshape(6, 2)  # 2 frames of 2 points
        >>> torch.equal(unstack_frames(stack_frames(S, 3)), S)
        True
    """
    check_tensor(points, "points", ("F", "P", None))
    frames, n, d = points.shape
    return points.transpose(1, 2).reshape(frames * d, n)


def nrsfm_error(shapes: torch.Tensor, ground_truth: torch.Tensor) -> torch.Tensor:
    r"""The normalised 3D error e3D of the NR-SfM benchmark, after one global Procrustes fit.

    The protocol of Akhter et al. (*Nonrigid Structure from Motion in Trajectory Space*,
    NeurIPS 2008; *Trajectory Space*, TPAMI 2011) as used by Dai, Li & He (*A Simple
    Prior-free Method for Non-Rigid Structure-from-Motion Factorization*, CVPR 2012) and
    later work. With :math:`X_{fp}` the reconstruction and :math:`Y_{fp}` the ground truth of
    point :math:`p` in frame :math:`f`, both with each frame's centroid removed,

    .. math::
        s = \frac{1}{3F} \sum_{f=1}^{F} \sum_{k=1}^{3}
            \sqrt{\frac{1}{P} \sum_{p=1}^{P} Y_{fpk}^2}, \qquad
        Q^* = \arg\min_{Q^\top Q = I} \sum_{f,p} \| Q X_{fp} - Y_{fp} \|^2,

    .. math::
        e_{3D} = \frac{1}{F P} \sum_{f,p} \frac{\| Q^* X_{fp} - Y_{fp} \|}{s} .

    :math:`s` is the mean over the ``3F`` rows of the ground truth's ``3F x P`` matrix of each
    row's standard deviation (``ddof=0``). :math:`Q^*` is **one** orthogonal matrix for the
    whole sequence (reflections allowed, since a monocular reconstruction is determined only up
    to a reflection), found in closed form from the SVD of the ``3 x 3`` cross-covariance
    (orthogonal Procrustes); it does not rescale. Per-frame alignment, or a similarity fit,
    would hide errors in the rotation or depth scale and gives numbers not comparable with the
    published tables.

    Args:
        shapes: (F, P, 3) the reconstruction, one shape per frame.
        ground_truth: (F, P, 3) the ground-truth shapes.

    Returns:
        () the mean normalised point error e3D.

    Raises:
        TypeError: an argument is not a floating tensor, or the dtypes differ.
        ShapeError: the shapes are not (F, P, 3) or differ.

    Note:
        Where the ground truth has no spread (:math:`s = 0`: every frame a single point), the
        error is left unnormalised (:math:`s` is taken as 1) rather than divided by zero; it is
        then the reconstruction's mean distance from its frame centroids. Gradients flow
        through the Procrustes SVD, which is differentiable where the cross-covariance has
        distinct singular values.

    Example:
        >>> Y = torch.tensor([[[1.0, 0, 0], [-1, 0, 0], [0, 2, 0], [0, -2, 1]]]).repeat(3, 1, 1)
        >>> R = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
        >>> nrsfm_error(2.0 + Y @ R.T, Y)  # a rotated, shifted copy
        tensor(0.)
    """
    sizes = check_tensor(shapes, "shapes", ("F", "P", 3))
    check_tensor(ground_truth, "ground_truth", ("F", "P", 3), sizes=sizes)
    check_values(shapes, "shapes")  # a NaN would fail deep inside the SVD
    check_values(ground_truth, "ground_truth")
    if shapes.dtype != ground_truth.dtype:
        raise TypeError(
            f"ground_truth: expected dtype {shapes.dtype} like shapes, got {ground_truth.dtype}"
        )
    x = shapes - shapes.mean(dim=1, keepdim=True)  # (F, P, 3)
    y = ground_truth - ground_truth.mean(dim=1, keepdim=True)  # (F, P, 3)
    s = y.square().mean(dim=1).sqrt().mean()  # () mean row std of the 3F x P matrix
    s = torch.where(s > 0, s, torch.ones_like(s))
    x, y = x / s, y / s
    # min_Q sum ||x Q - y||^2 over rows (Q = Q*^T acting on rows): Q = U V^T of x^T y = U S V^T
    cross = torch.einsum("fpi,fpj->ij", x, y)  # (3, 3)
    aligned = x @ nearest_rotation(cross, allow_reflection=True)  # (F, P, 3)
    return (aligned - y).norm(dim=-1).mean()
