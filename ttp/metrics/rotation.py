r"""Viewpoint error: the geodesic angle between predicted and ground-truth rotations."""

from __future__ import annotations

import math

import torch

from ttp.geometry import check_tensor, check_values, geodesic_distance

__all__ = ["rotation_error"]


def rotation_error(
    rotation: torch.Tensor, target: torch.Tensor, degrees: bool = True
) -> torch.Tensor:
    r"""The geodesic angle between each predicted rotation and its ground truth.

    .. math::
        e = \angle(R^\top R^*) = \operatorname{atan2}\big(|\operatorname{vee}(R^\top R^*)|,\;
        (\operatorname{tr}(R^\top R^*) - 1)/2\big) \in [0, \pi]

    the angle of the relative rotation, computed by :func:`ttp.geometry.geodesic_distance`
    (``atan2``, accurate at both ends). This is the viewpoint error of Tulsiani & Malik
    (*Viewpoints and Keypoints*, CVPR 2015) reported on PASCAL3D+ as its median and as the
    fraction under :math:`\pi/6` ("Acc_pi/6"); those summaries are left to the caller
    (``e.median()``, ``(e < 30).float().mean()``).

    Args:
        rotation: (B, 3, 3) predicted rotation matrices.
        target: (B, 3, 3) ground-truth rotation matrices, the dtype of ``rotation``.
        degrees: return degrees (default) rather than radians.

    Returns:
        (B,) angles in [0, 180] degrees (or [0, pi] radians).

    Raises:
        TypeError: a non-tensor, a non-floating dtype, or differing dtypes.
        ShapeError: the shapes are not (B, 3, 3) or differ.

    Note:
        At angles 0 and pi the angle is not differentiable; the gradient there is the zero
        subgradient (finite), as in :func:`~ttp.geometry.geodesic_distance`. The inputs are
        assumed to be rotations; they are not re-orthonormalised.

    Example:
        >>> from ttp.geometry import so3_exp
        >>> R = so3_exp(torch.tensor([[0.0, 0.0, math.pi / 2], [0.0, 0.0, 0.0]]))
        >>> rotation_error(R, torch.eye(3).expand(2, 3, 3))
        tensor([90.,  0.])
    """
    sizes = check_tensor(rotation, "rotation", ("B", 3, 3))
    check_tensor(target, "target", ("B", 3, 3), sizes=sizes)
    check_values(rotation, "rotation")
    check_values(target, "target")
    if target.dtype != rotation.dtype:
        raise TypeError(
            f"target: expected dtype {rotation.dtype} like rotation, got {target.dtype}"
        )
    angle = geodesic_distance(rotation, target)  # (B,)
    return angle * (180.0 / math.pi) if degrees else angle
