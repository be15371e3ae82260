r"""The deformation L2 regulariser: deformed meshes should stay close to the template."""

from __future__ import annotations

import torch

from ttp.geometry.validation import as_dtype_of, check_tensor, check_values

from ._common import check_like, check_reduction, reduce_loss

__all__ = ["deformation_loss"]


def deformation_loss(
    verts: torch.Tensor, template: torch.Tensor, *, reduction: str = "mean"
) -> torch.Tensor:
    r"""The mean squared displacement of the vertices from the template.

    .. math::
        L = \frac1N \sum_i \|V_i - T_i\|^2

    An L2 penalty on the deformation :math:`V - T` (the shape analogue of the ridge on the
    coefficients): it keeps the reconstruction near the template, so it can neither shrink
    nor swell far from the template's size and volume, which the image losses alone do not
    fix under weak perspective (a scale of the shape trades against the camera scale).

    Args:
        verts: (B, N, 3) deformed vertices, object frame.
        template: (N, 3) or (B, N, 3) template vertices; same dtype and device.
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss, squared template units.

    Note:
        N = 0 gives 0.

    Example:
        >>> template = torch.zeros(2, 3)
        >>> verts = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
        >>> deformation_loss(verts, template)
        tensor(0.5000)
    """
    sizes = check_tensor(verts, "verts", ("B", "N", 3))
    check_values(verts, "verts")
    spec = ("N", 3) if isinstance(template, torch.Tensor) and template.dim() == 2 else ("B", "N", 3)
    template = as_dtype_of(template, verts)
    check_tensor(template, "template", spec, sizes=sizes)
    check_like(template, "template", verts, "verts")
    check_values(template, "template")
    check_reduction(reduction)
    displacement = verts - template
    squared = (displacement * displacement).sum(-1)
    values = squared.mean(-1) if squared.shape[-1] else squared.sum(-1)
    return reduce_loss(values, reduction)
