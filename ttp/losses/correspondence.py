r"""Losses on the 2D points and visibilities the network regresses: the cycle loss against the
projection of the reconstructed mesh, the visibility loss against the z-buffer, and the
keypoint reprojection loss.

All image coordinates are NDC (:doc:`/conventions`); squared distances are in NDC units squared.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ttp.geometry.validation import as_dtype_of, check_tensor, check_values

from ._common import check_input, check_reduction, reduce_loss, weighted_mean

__all__ = ["cycle_loss", "keypoint_reprojection_loss", "visibility_loss"]


def cycle_loss(
    points: torch.Tensor,
    projected: torch.Tensor,
    visibility: torch.Tensor | None = None,
    *,
    reduction: str = "mean",
) -> torch.Tensor:
    r"""The regressed 2D points against the projection of the reconstructed mesh.

    .. math::
        L = \frac{\sum_i v_i \|u_i - \pi_i\|^2}{\sum_i v_i}

    with :math:`u` the regressed points and :math:`\pi` the projection of the vertices the
    solver reconstructs from them (``PoseDeformSolver(...).projected``): the visibility-weighted
    mean of the solver's residuals, which closes the cycle image -> points -> mesh -> image.

    Args:
        points: (B, N, 2) regressed image points, NDC.
        projected: (B, N, 2) projected mesh vertices, NDC.
        visibility: (B, N) weights in [0, 1], or None (all ones: the plain mean).
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss, NDC units squared.

    Note:
        Where the visibilities of a sample sum to 0 its loss is 0 with zero gradients (to the
        visibilities too). Normalising by :math:`\sum_i v_i` keeps the loss from rewarding
        visibilities that shrink towards 0; detach ``visibility`` if it should only weight.

    Example:
        >>> points = torch.tensor([[[0.0, 0.0], [1.0, 0.0]]])
        >>> projected = torch.tensor([[[0.0, 0.0], [0.0, 0.0]]])
        >>> cycle_loss(points, projected), cycle_loss(points, projected, torch.tensor([[1.0, 0.0]]))
        (tensor(0.5000), tensor(0.))
    """
    sizes = check_tensor(points, "points", ("B", "N", 2))
    check_values(points, "points")
    projected = check_input(projected, "projected", ("B", "N", 2), sizes, points, "points")
    if visibility is not None:
        visibility = check_input(
            visibility, "visibility", ("B", "N"), sizes, points, "points", low=0.0, high=1.0
        )
    check_reduction(reduction)
    residual = points - projected
    values = weighted_mean((residual * residual).sum(-1), visibility, dim=1)
    return reduce_loss(values, reduction)


def visibility_loss(
    visibility: torch.Tensor, target: torch.Tensor, *, reduction: str = "mean"
) -> torch.Tensor:
    r"""Binary cross-entropy between predicted visibilities and the z-buffer's.

    .. math::
        L = -\frac1N \sum_i \big(z_i \log v_i + (1 - z_i) \log(1 - v_i)\big)

    with :math:`v` the predicted visibilities (probabilities, e.g. after a sigmoid) and
    :math:`z` the visibilities the rasteriser's z-buffer gives the same vertices (``ttp.render``;
    pass them as a float tensor, e.g. ``target.float()`` for a bool one). The target carries no
    gradient.

    Args:
        visibility: (B, N) predicted visibilities in [0, 1].
        target: (B, N) z-buffer visibilities in [0, 1], on the device of ``visibility`` (cast
            to its dtype).
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss, nats.

    Note:
        As in :func:`torch.nn.functional.binary_cross_entropy`, the logarithms are clamped
        at -100, so a confident wrong prediction (:math:`v = 0` where :math:`z = 1`) costs
        100 with a finite gradient rather than inf. N = 0 gives 0.

    Example:
        >>> v = torch.tensor([[0.5, 0.5]])
        >>> visibility_loss(v, torch.tensor([[1.0, 0.0]]))
        tensor(0.6931)
    """
    sizes = check_tensor(visibility, "visibility", ("B", "N"))
    target = as_dtype_of(target, visibility)
    check_tensor(target, "target", ("B", "N"), sizes=sizes)
    check_values(visibility, "visibility", low=0.0, high=1.0)
    check_values(target, "target", low=0.0, high=1.0)
    if target.device != visibility.device:
        raise TypeError(
            f"target: expected device {visibility.device} like visibility, got {target.device}"
        )
    check_reduction(reduction)
    bce = F.binary_cross_entropy(visibility, target.detach().to(visibility.dtype), reduction="none")
    return reduce_loss(weighted_mean(bce, None, dim=1), reduction)


def keypoint_reprojection_loss(
    points: torch.Tensor,
    keypoints: torch.Tensor,
    keypoint_matrix: torch.Tensor,
    visibility: torch.Tensor | None = None,
    *,
    reduction: str = "mean",
) -> torch.Tensor:
    r"""The L1 distance of the predicted keypoints to the annotated ones, over the visible ones.

    The predicted keypoints are fixed combinations of the projected vertices, :math:`K u`
    (:func:`ttp.geometry.keypoint_matrix`; a weak-perspective projection is affine, so
    projecting the 3D keypoints :math:`K X` gives the same points). Per sample:

    .. math::
        L = \frac{\sum_k v_k \,\|(K u)_k - y_k\|_1}{\sum_k v_k}

    (the L1 norm sums the two coordinates). The batch reduction weights samples equally.

    Args:
        points: (B, N, 2) projected mesh vertices (or regressed points), NDC.
        keypoints: (B, P, 2) annotated keypoints, NDC.
        keypoint_matrix: (P, N) keypoint matrix, rows summing to one.
        visibility: (B, P) keypoint visibilities in [0, 1] (1 for annotated), or None (all
            annotated).
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss, NDC units.

    Note:
        A sample without visible keypoints (:math:`\sum_k v_k = 0`) gives 0 with zero
        gradients.

    Example:
        >>> from ttp.geometry import keypoint_matrix
        >>> K = keypoint_matrix([0, [1, 2]], 3)
        >>> points = torch.tensor([[[0.0, 0.0], [0.2, 0.0], [0.4, 0.0]]])
        >>> keypoints = torch.tensor([[[0.1, 0.1], [0.3, 0.0]]])
        >>> keypoint_reprojection_loss(points, keypoints, K)
        tensor(0.1000)
    """
    sizes = check_tensor(points, "points", ("B", "N", 2))
    check_values(points, "points")
    keypoints = check_input(keypoints, "keypoints", ("B", "P", 2), sizes, points, "points")
    keypoint_matrix = check_input(
        keypoint_matrix, "keypoint_matrix", ("P", "N"), sizes, points, "points"
    )
    if visibility is not None:
        visibility = check_input(
            visibility, "visibility", ("B", "P"), sizes, points, "points", low=0.0, high=1.0
        )
    check_reduction(reduction)
    predicted = torch.einsum("pn,bnd->bpd", keypoint_matrix, points)
    values = weighted_mean((predicted - keypoints).abs().sum(-1), visibility, dim=1)
    return reduce_loss(values, reduction)
