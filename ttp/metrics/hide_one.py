r"""Hide-one-keypoint reconstruction: how well a model predicts a keypoint it was not shown.

For every image with at least ``min_visible`` visible keypoints and every visible keypoint
:math:`j` of it, :math:`j` is hidden, the model is fitted to the other visible keypoints of
that image (a camera and shape solve for a 3D model, a 2D similarity for a 2D layout), and
its prediction of :math:`j` is compared with the annotation: PCK at fractions of the
instance's bounding-box size (:func:`~ttp.metrics.keypoint_pck_per_keypoint`), per keypoint,
and macro-averaged over the keypoints that have queries. A 3D model that has learned the
category's shape predicts hidden keypoints that a 2D layout cannot (a wing behind the body
at a new viewpoint).

The same protocol serves any predictor: :func:`hide_one_predictions` calls
``predict(points, visibility) -> (Q, P, 2)`` on the queries' remaining keypoints.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch

from ttp.geometry import check_tensor

from .alignment import similarity_align_2d
from .keypoints import keypoint_pck_per_keypoint

__all__ = [
    "HideOneQueries",
    "HideOneResult",
    "hide_one_pck",
    "hide_one_predictions",
    "hide_one_queries",
    "procrustes_mean_2d",
]


class HideOneQueries(NamedTuple):
    """Every (image, visible keypoint) pair of the protocol.

    Attributes:
        image: (Q,) int64 image indices.
        keypoint: (Q,) int64 hidden keypoints.
        remaining: (Q, P) the image's visibilities with the hidden keypoint set to 0.
    """

    image: torch.Tensor
    keypoint: torch.Tensor
    remaining: torch.Tensor


class HideOneResult(NamedTuple):
    """Hide-one PCK.

    Attributes:
        pck: (T,) the macro average over the keypoints that have queries, per threshold.
        per_keypoint: (T, P) per keypoint (0 for a keypoint without queries).
        queried: (P,) bool, the keypoints that have queries.
    """

    pck: torch.Tensor
    per_keypoint: torch.Tensor
    queried: torch.Tensor


def hide_one_queries(visibility: torch.Tensor, min_visible: int = 5) -> HideOneQueries:
    """The queries of the protocol: every visible keypoint of every image with at least
    ``min_visible`` visible keypoints (so at least ``min_visible - 1`` remain to fit).

    Args:
        visibility: (N, P) 0/1 (float or bool).
        min_visible: the fewest visible keypoints an evaluated image has.

    Returns:
        :class:`HideOneQueries`, in image order, then keypoint order.

    Example:
        >>> q = hide_one_queries(torch.tensor([[1.0, 1, 0], [1, 0, 0]]), min_visible=2)
        >>> q.image.tolist(), q.keypoint.tolist(), q.remaining.tolist()
        ([0, 0], [0, 1], [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    """
    if isinstance(visibility, torch.Tensor) and visibility.dtype == torch.bool:
        visibility = visibility.to(torch.float64)
    check_tensor(visibility, "visibility", ("N", "P"))
    if isinstance(min_visible, bool) or not isinstance(min_visible, int):
        raise TypeError(f"min_visible: expected an int, got {min_visible!r}")
    if min_visible < 1:
        raise ValueError(f"min_visible: expected a positive int, got {min_visible!r}")
    v = visibility
    eligible = (v > 0).sum(-1) >= min_visible
    image, keypoint = torch.nonzero((v > 0) & eligible[:, None], as_tuple=True)
    remaining = v[image].clone()
    remaining[torch.arange(len(image)), keypoint] = 0.0
    return HideOneQueries(image, keypoint, remaining)


def hide_one_predictions(
    predict: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    points: torch.Tensor,
    queries: HideOneQueries,
    *,
    chunk_size: int = 8192,
) -> torch.Tensor:
    """(Q, 2) each query's prediction of its hidden keypoint.

    Args:
        predict: ``predict(points (q, P, 2), visibility (q, P)) -> (q, P, 2)``, the model's
            keypoints fitted to the visible ones (e.g. the projection of a 3D model solved
            on them); called without gradients, ``chunk_size`` queries at a time.
        points: (N, P, 2) the annotated keypoints.
        queries: from :func:`hide_one_queries` on the same images.
        chunk_size: queries per call of ``predict``.

    Returns:
        (Q, 2) the predicted hidden keypoints.
    """
    check_tensor(points, "points", ("N", "P", 2))
    found = []
    with torch.no_grad():
        for start in range(0, len(queries.image), chunk_size):
            rows = slice(start, start + chunk_size)
            fitted = predict(points[queries.image[rows]], queries.remaining[rows])
            picked = fitted[torch.arange(fitted.shape[0]), queries.keypoint[rows]]
            found.append(picked)
    if not found:
        return points.new_zeros(0, 2)
    return torch.cat(found)


def hide_one_pck(
    predicted: torch.Tensor,
    points: torch.Tensor,
    queries: HideOneQueries,
    normalizer: float | torch.Tensor,
    thresholds: Sequence[float] = (0.1, 0.15),
) -> HideOneResult:
    """PCK of the hidden-keypoint predictions.

    Every query is an instance with a single visible keypoint (the hidden one), so
    :func:`~ttp.metrics.keypoint_pck_per_keypoint` gives, per keypoint, the fraction of its
    hidden instances within each threshold.

    Args:
        predicted: (Q, 2) from :func:`hide_one_predictions`.
        points: (N, P, 2) the annotated keypoints.
        queries: the queries of the predictions.
        normalizer: the images' ``max(bbox width, height)`` in the units of ``points``: a
            number, or (N,) per image (2 for keypoints from
            :func:`~ttp.data.normalize_by_box`).
        thresholds: fractions of the normaliser.

    Returns:
        :class:`HideOneResult`.

    Raises:
        ValueError: no queries (a PCK of nothing is undefined).
    """
    sizes = check_tensor(points, "points", ("N", "P", 2))
    check_tensor(predicted, "predicted", (len(queries.image), 2))
    if len(queries.image) == 0:  # the mean of nothing (docs/conventions, empty batches)
        raise ValueError("queries: expected at least one query, got none (no eligible image)")
    q, num = len(queries.image), sizes["P"]
    rows = torch.arange(q)
    hidden = queries.keypoint
    guess = points.new_zeros(q, num, 2)
    target = points.new_zeros(q, num, 2)
    guess[rows, hidden] = predicted.to(points.dtype)
    target[rows, hidden] = points[queries.image, hidden]
    visibility = torch.zeros(q, num, dtype=torch.bool, device=points.device)
    visibility[rows, hidden] = True
    if isinstance(normalizer, torch.Tensor) and normalizer.dim() > 0:
        per_query = normalizer.to(points.dtype)[queries.image]
    else:
        per_query = points.new_full((q,), float(normalizer))
    per_keypoint = keypoint_pck_per_keypoint(guess, target, visibility, per_query, thresholds)
    queried = torch.bincount(hidden, minlength=num) > 0
    return HideOneResult(per_keypoint[:, queried].mean(1), per_keypoint, queried)


def procrustes_mean_2d(
    points: torch.Tensor, visibility: torch.Tensor, *, iterations: int = 30
) -> torch.Tensor:
    """(P, 2) the mean 2D layout of keypoints by generalised Procrustes with missing entries.

    Alternately aligns every image's visible keypoints to the mean by a 2D similarity
    (:func:`~ttp.metrics.similarity_align_2d`, mirrors allowed: objects face left or right)
    and averages each keypoint over the images where it is visible; the result has zero mean
    and unit RMS radius. It is the 2D baseline of the hide-one protocol: the layout aligned
    to the remaining keypoints predicts the hidden one.

    Args:
        points: (N, P, 2) keypoints.
        visibility: (N, P) 0/1; every keypoint must be visible somewhere.
        iterations: alignment rounds.

    Returns:
        (P, 2) the layout.
    """
    sizes = check_tensor(points, "points", ("N", "P", 2))
    if isinstance(visibility, torch.Tensor) and visibility.dtype == torch.bool:
        visibility = visibility.to(points.dtype)
    check_tensor(visibility, "visibility", ("N", "P"), sizes=sizes)
    v = visibility.to(points.dtype)
    count = v.sum(0)
    if bool((count == 0).any()):
        raise ValueError("visibility: every keypoint must be visible in at least one image")
    mean = (points * v[..., None]).sum(0) / count[:, None]
    for _ in range(iterations):
        mean = mean - mean.mean(0)
        mean = mean / mean.square().sum(-1).mean().sqrt()
        aligned = similarity_align_2d(points, mean.expand_as(points), v, allow_mirror=True).apply(
            points
        )
        mean = (aligned * v[..., None]).sum(0) / count[:, None]
    mean = mean - mean.mean(0)
    return mean / mean.square().sum(-1).mean().sqrt()
