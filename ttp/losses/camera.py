r"""Supervision of the camera by a ground-truth one (the oracle of the reproduction example)."""

from __future__ import annotations

import torch

from ttp.geometry import WeakPerspectiveCamera

from ._common import check_reduction, reduce_loss

__all__ = ["camera_loss"]


def camera_loss(
    camera: WeakPerspectiveCamera,
    target: WeakPerspectiveCamera,
    *,
    reduction: str = "mean",
) -> torch.Tensor:
    r"""The distance of predicted weak-perspective cameras to ground-truth ones.

    .. math::
        L = \|R - R^*\|_F^2 + \|t - t^*\|^2 + (\log s - \log s^*)^2

    The chordal distance of the rotations is smooth everywhere (unlike the geodesic angle at
    0 and :math:`\pi`) and equals :math:`8 \sin^2(\theta / 2)` for an angle :math:`\theta`
    between them; translations are NDC, scales compared by their ratio.

    Args:
        camera: B predicted cameras.
        target: B ground-truth cameras.
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss.

    Raises:
        TypeError: an argument that is not a :class:`~ttp.geometry.WeakPerspectiveCamera`.
        ValueError: cameras of different batch sizes.

    Example:
        >>> from ttp.geometry import so3_exp
        >>> R = so3_exp(torch.tensor([[0.0, 0.0, torch.pi / 2]]))
        >>> a = WeakPerspectiveCamera(R, torch.zeros(1, 2), torch.ones(1))
        >>> b = WeakPerspectiveCamera(torch.eye(3)[None], torch.zeros(1, 2), torch.ones(1))
        >>> round(float(camera_loss(a, b)), 4)  # 8 sin^2(45 deg)
        4.0
    """
    for name, value in (("camera", camera), ("target", target)):
        if not isinstance(value, WeakPerspectiveCamera):
            raise TypeError(f"{name}: expected a WeakPerspectiveCamera, got {type(value).__name__}")
    if camera.batch_size != target.batch_size:
        raise ValueError(
            f"target: expected {camera.batch_size} cameras like camera, got {target.batch_size}"
        )
    check_reduction(reduction)
    rotation = (camera.rotation - target.rotation.to(camera.rotation)).square().sum((-2, -1))
    translation = (camera.translation - target.translation.to(camera.translation)).square()
    scale = torch.log(camera.scale / target.scale.to(camera.scale)).square()
    return reduce_loss(rotation + translation.sum(-1) + scale, reduction)
