r"""Silhouette IoU: the mask metric of CMR (Kanazawa et al., ECCV 2018) and TTP."""

from __future__ import annotations

import torch

from ttp.geometry import as_dtype_of, check_tensor
from ttp.geometry.validation import check_choice, check_values

__all__ = ["mask_iou"]


def mask_iou(silhouette: torch.Tensor, mask: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    r"""Soft intersection over union of a rendered silhouette and a ground-truth mask, per image.

    .. math::
        \operatorname{IoU} = \frac{\sum_{h,w} m\,\hat m}{\sum_{h,w} (m + \hat m - m\,\hat m)}

    with :math:`\hat m` the silhouette and :math:`m` the mask, summed over the pixels of each
    image. The silhouette is **not thresholded**: CMR's evaluation (``benchmark/evaluate.py``
    of Kanazawa et al., *Learning Category-Specific Mesh Reconstruction from Image
    Collections*, ECCV 2018) feeds the rasteriser's soft silhouette in :math:`[0, 1]` to this
    formula, and TTP (Kokkinos & Kokkinos, NeurIPS 2021) reports the same number; for binary
    inputs it is the usual IoU. Numbers computed on a thresholded silhouette are higher at
    soft edges and not comparable. ``"mean"`` is the mean over images (the published
    "mask IoU"), not the IoU of the pooled pixels.

    Args:
        silhouette: (B, H, W) rendered silhouette in [0, 1] (bool: 0 or 1).
        mask: (B, H, W) ground-truth mask in [0, 1] (bool: 0 or 1), cast to the dtype of
            ``silhouette``.
        reduction: ``"mean"`` (the mean over the batch) or ``"none"`` (one value per image).

    Returns:
        () the mean IoU for ``"mean"``; (B,) per-image IoUs for ``"none"``.

    Raises:
        TypeError: a non-tensor or an integer dtype.
        ShapeError: the shapes are not (B, H, W) or differ.
        ValueError: an unknown ``reduction``, or values that are not finite or outside
            [0, 1] (a 0-255 mask, say).

    Note:
        An image whose silhouette and mask are both empty (a union of exactly 0) has IoU 1:
        the prediction agrees with the ground truth. Its gradient is 0. Any positive union,
        however small, is divided as it is (the intersection never exceeds the union), so
        the value is never NaN for inputs in :math:`[0, 1]`.

    Example:
        >>> mask = torch.zeros(2, 4, 4)
        >>> mask[:, :2] = 1.0  # the top half
        >>> silhouette = torch.zeros(2, 4, 4)
        >>> silhouette[0, :, :2] = 1.0  # the left half: 4 of 12 pixels shared
        >>> silhouette[1] = 0.5 * mask[1]  # a half-transparent copy
        >>> mask_iou(silhouette, mask, reduction="none")
        tensor([0.3333, 0.5000])
    """
    if isinstance(silhouette, torch.Tensor) and silhouette.dtype == torch.bool:
        silhouette = silhouette.to(torch.get_default_dtype())
    sizes = check_tensor(silhouette, "silhouette", ("B", "H", "W"))
    mask = as_dtype_of(mask, silhouette)
    check_tensor(mask, "mask", ("B", "H", "W"), sizes=sizes)
    check_choice(reduction, "reduction", ("mean", "none"))
    check_values(silhouette, "silhouette", low=0.0, high=1.0)
    check_values(mask, "mask", low=0.0, high=1.0)
    product = mask * silhouette
    intersection = product.sum(dim=(1, 2))  # (B,)
    union = (mask + silhouette - product).sum(dim=(1, 2))  # (B,)
    empty = union <= 0
    safe_union = torch.where(empty, torch.ones_like(union), union)
    iou = torch.where(empty, torch.ones_like(union), intersection / safe_union)  # (B,)
    if reduction == "mean" and iou.numel() == 0:
        raise ValueError("silhouette: expected at least one image for the mean IoU, got B = 0")
    return iou.mean() if reduction == "mean" else iou
