r"""Texture losses between a render and the image, on the object: masked L1, masked SSIM and a
perceptual (LPIPS-style) distance through any feature network.

Images are ``(B, C, H, W)`` in [0, 1] and masks ``(B, H, W)`` in [0, 1]
(:doc:`/conventions`). A mask weights the pixels of the L1 and SSIM terms and, multiplied
into both images first, keeps the background out of the SSIM windows and out of the features.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from ttp.geometry.validation import ShapeError, check_tensor

from ._common import check_input, check_reduction, reduce_loss, weighted_mean

__all__ = ["perceptual_loss", "texture_l1_loss", "texture_ssim_loss"]


def _check_images(
    render: object, image: object, mask: object | None
) -> tuple[dict[str, int], torch.Tensor | None]:
    sizes = check_tensor(render, "render", ("B", "C", "H", "W"))
    image = check_input(image, "image", ("B", "C", "H", "W"), sizes, render, "render")
    if mask is None:
        return sizes, None
    check_tensor(mask, "mask", ("B", "H", "W"), sizes=sizes)
    if mask.device != render.device:
        raise TypeError(f"mask: expected device {render.device} like render, got {mask.device}")
    return sizes, mask.to(render.dtype)


def texture_l1_loss(
    render: torch.Tensor, image: torch.Tensor, mask: torch.Tensor, *, reduction: str = "mean"
) -> torch.Tensor:
    r"""The mean absolute colour difference over the mask.

    .. math::
        L = \frac{\sum_p m_p \tfrac1C \sum_c |r_{cp} - x_{cp}|}{\sum_p m_p}

    Args:
        render: (B, C, H, W) rendered images.
        image: (B, C, H, W) images; same dtype and device.
        mask: (B, H, W) masks in [0, 1] (the object's, or the render's silhouette), on the
            same device (cast to the dtype of ``render``).
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss.

    Note:
        An empty mask gives 0 with zero gradients.

    Example:
        >>> render, image = torch.ones(1, 3, 1, 2), torch.zeros(1, 3, 1, 2)
        >>> texture_l1_loss(render, image, torch.tensor([[[1.0, 0.0]]]))
        tensor(1.)
    """
    _, m = _check_images(render, image, mask)
    check_reduction(reduction)
    difference = (render - image).abs().mean(1).flatten(1)  # (B, HW)
    return reduce_loss(weighted_mean(difference, m.flatten(1), dim=1), reduction)


def texture_ssim_loss(
    render: torch.Tensor,
    image: torch.Tensor,
    mask: torch.Tensor,
    *,
    window_size: int = 11,
    reduction: str = "mean",
) -> torch.Tensor:
    r"""The structural dissimilarity :math:`(1 - \mathrm{SSIM})/2` averaged over the mask.

    The SSIM map is ``kornia.metrics.ssim`` (Gaussian window, :math:`\sigma = 1.5`,
    ``window_size`` taps, data range 1, reflect padding) of the two images multiplied by the
    mask; :math:`(1 - \mathrm{SSIM})/2` (``kornia.losses.ssim_loss``'s scale, in [0, 1]) is
    averaged over the channels and, weighted by the mask, over the pixels.

    Args:
        render: (B, C, H, W) rendered images in [0, 1].
        image: (B, C, H, W) images in [0, 1]; same dtype and device.
        mask: (B, H, W) masks in [0, 1], on the same device (cast to the dtype of ``render``).
        window_size: the odd number of taps of the Gaussian window.
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss in [0, 1].

    Note:
        An empty mask gives 0 with zero gradients.

    Example:
        >>> image = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(0))
        >>> mask = torch.ones(1, 16, 16)
        >>> bool(texture_ssim_loss(image, image, mask) < 1e-6)
        True
        >>> bool(texture_ssim_loss(image.flip(-1), image, mask) > 0.1)
        True
    """
    from kornia.metrics import ssim

    _, m = _check_images(render, image, mask)
    check_reduction(reduction)
    if not isinstance(window_size, int) or window_size < 1 or window_size % 2 == 0:
        raise ValueError(f"window_size: expected a positive odd int, got {window_size!r}")
    m4 = m[:, None]
    similarity = ssim(render * m4, image * m4, window_size, max_val=1.0)
    dissimilarity = (0.5 * (1.0 - similarity)).mean(1).flatten(1)  # (B, HW)
    return reduce_loss(weighted_mean(dissimilarity, m.flatten(1), dim=1), reduction)


def _unit_channels(features: torch.Tensor) -> torch.Tensor:
    """Features divided by their norm over the channels (0 where the norm is 0)."""
    squared = (features * features).sum(1, keepdim=True)
    positive = squared > 0
    norm = torch.where(positive, squared, torch.ones_like(squared)).sqrt()
    return torch.where(positive, features / norm, torch.zeros_like(features))


def perceptual_loss(
    render: torch.Tensor,
    image: torch.Tensor,
    network: Callable[[torch.Tensor], Sequence[torch.Tensor]],
    *,
    mask: torch.Tensor | None = None,
    weights: Sequence[torch.Tensor] | None = None,
    reduction: str = "mean",
) -> torch.Tensor:
    r"""An LPIPS-style distance between two images through a feature network you supply.

    .. math::
        L = \sum_l \frac{1}{H_l W_l} \sum_{h, w} \sum_c w_{lc}\,
        \big(\hat f^{\,l}_{chw}(r) - \hat f^{\,l}_{chw}(x)\big)^2

    where :math:`f^l` are the network's feature maps and :math:`\hat f^l` is :math:`f^l`
    divided by its norm over the channels at each pixel (Zhang et al., *The unreasonable
    effectiveness of deep features as a perceptual metric*, CVPR 2018). Without ``weights``
    every :math:`w_{lc} = 1`. LPIPS itself is this formula with an ImageNet VGG or AlexNet as
    the network (its inputs scaled to [-1, 1] and shifted as LPIPS does, inside ``network``)
    and the learned non-negative ``lin`` layers as ``weights``; such weights cannot be
    downloaded here, so any network works, e.g. a small random convolutional one.

    The two images go through the network as one batch of 2B (the render first).

    Args:
        render: (B, C, H, W) rendered images.
        image: (B, C, H, W) images; same dtype and device.
        network: maps (2B, C, H, W) images to a sequence of L feature maps
            (2B, C_l, H_l, W_l); called once.
        mask: (B, H, W) masks multiplied into both images first, or None.
        weights: L tensors (C_l,) of non-negative channel weights, or None.
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss.

    Raises:
        TypeError: the network returns something other than a sequence of tensors.
        ShapeError: a feature map that is not (2B, C_l, H_l, W_l), or weights that do not
            match the feature maps.

    Note:
        At a pixel where a feature vector is zero its normalised vector is taken to be zero,
        with zero gradient.

    Example:
        >>> import torch.nn.functional as F
        >>> network = lambda x: [x, F.avg_pool2d(x, 2)]
        >>> image = torch.rand(2, 3, 8, 8, generator=torch.Generator().manual_seed(0))
        >>> perceptual_loss(image, image, network)
        tensor(0.)
    """
    sizes, m = _check_images(render, image, mask)
    check_reduction(reduction)
    if m is not None:
        render, image = render * m[:, None], image * m[:, None]
    batch = sizes["B"]
    features = network(torch.cat((render, image)))
    if isinstance(features, torch.Tensor) or not isinstance(features, Sequence):
        raise TypeError(
            f"network: expected it to return a sequence of feature maps, "
            f"got {type(features).__name__}"
        )
    if weights is not None and len(weights) != len(features):
        raise ShapeError(
            f"weights: expected one tensor per feature map ({len(features)}), got {len(weights)}"
        )
    total = render.new_zeros(batch)
    for layer, f in enumerate(features):
        layer_sizes = check_tensor(f, f"network output {layer}", (2 * batch, "C", None, None))
        unit = _unit_channels(f)
        difference = unit[:batch] - unit[batch:]
        squared = difference * difference
        if weights is not None:
            w = weights[layer]
            check_tensor(w, f"weights[{layer}]", ("C",), sizes=dict(layer_sizes))
            squared = squared * w.to(squared.dtype)[None, :, None, None]
        total = total + squared.sum(1).flatten(1).mean(-1)
    return reduce_loss(total, reduction)
