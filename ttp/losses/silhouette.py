r"""Losses against a foreground mask: the two Chamfer terms between the 2D points and the
silhouette, and the mask and soft-IoU losses of a rendered soft silhouette.

Units. Both Chamfer terms measure Euclidean distances in *NDC units of the image width*: a
distance of :math:`d` pixels is :math:`2 d / W`. For a square image this is exactly the NDC
distance. For a non-square image (``H != W``) NDC is anisotropic (a pixel is :math:`2/W` wide
and :math:`2/H` tall), and the distances are taken in pixels, scaled by :math:`2/W` on both
axes, i.e. the NDC distance after the y axis is stretched by :math:`H/W`; a distance transform
stays a Euclidean distance, and the two terms stay in the same units.

Masks are binarised at ``threshold`` (0.5): a pixel belongs to the object when
``mask >= threshold``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ttp.geometry.validation import as_dtype_of, check_tensor, check_values

from ._common import check_reduction, reduce_loss, safe_sqrt, weighted_mean

__all__ = [
    "chamfer_consistency_loss",
    "chamfer_coverage_loss",
    "mask_loss",
    "silhouette_distance_field",
    "soft_iou_loss",
]


def _check_mask(
    mask: object,
    name: str,
    sizes: dict[str, int],
    ref: torch.Tensor,
    ref_name: str,
    *,
    high: float | None = 1.0,
) -> torch.Tensor:
    """A ``(B, H, W)`` bool or floating tensor on ``ref``'s device, cast to ``ref``'s dtype,
    with values in ``[0, high]``."""
    mask = as_dtype_of(mask, ref)
    check_tensor(mask, name, ("B", "H", "W"), sizes=sizes)
    if mask.device != ref.device:
        raise TypeError(f"{name}: expected device {ref.device} like {ref_name}, got {mask.device}")
    check_values(mask, name, low=0.0, high=high)
    return mask.to(ref.dtype)


def _check_points(points: object) -> dict[str, int]:
    """``(B, N, 2)`` with N > 0 and finite: a NaN point would be clamped into the image by
    the sampling and give a finite, wrong loss (or crash ``grid_sample``'s backward)."""
    sizes = check_tensor(points, "points", ("B", "N", 2))
    if sizes["N"] == 0:
        raise ValueError("points: expected at least one point, got shape (B, 0, 2)")
    check_values(points, "points")
    return sizes


def _check_positive_int(value: object, name: str) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name}: expected a positive int, got {value!r}")


def silhouette_distance_field(mask: torch.Tensor, *, threshold: float = 0.5) -> torch.Tensor:
    r"""The distance from every pixel to the object, in NDC units of the width.

    .. math::
        D(p) = \frac{2}{W} \min_{q:\, m(q) \ge \text{threshold}} \|p - q\|_{\text{pixels}}

    computed by SciPy's exact Euclidean distance transform
    (``scipy.ndimage.distance_transform_edt``), one image at a time on the CPU, in float64,
    then returned in ``mask``'s dtype and device. OpenCV's ``distanceTransform`` with
    ``DIST_MASK_PRECISE`` is as exact but not repeatable: it returns values one float32 ulp
    apart from one call to the next on the same mask, enough to make a resumed training run
    drift from an uninterrupted one. :math:`D = 0` on the object. It is the input of
    :func:`chamfer_consistency_loss`: compute it once per mask (with the data, not in the
    training step). It is not differentiable, and need not be: masks are data.

    Args:
        mask: (B, H, W) masks in [0, 1].
        threshold: pixels with ``mask >= threshold`` belong to the object.

    Returns:
        (B, H, W) distances, detached; non-square images: see the module docstring.

    Note:
        An empty mask (no pixel at or above ``threshold``) has no object to measure against;
        its field is all zeros, so :func:`chamfer_consistency_loss` is 0 there.

    Example:
        >>> mask = torch.zeros(1, 4, 4)
        >>> mask[0, 1:3, 1:3] = 1.0
        >>> silhouette_distance_field(mask)[0, 0]
        tensor([0.7071, 0.5000, 0.5000, 0.7071])
    """
    from scipy.ndimage import distance_transform_edt

    if isinstance(mask, torch.Tensor) and mask.dtype == torch.bool:
        mask = mask.to(torch.get_default_dtype())
    check_tensor(mask, "mask", ("B", "H", "W"))
    _, _, width = mask.shape
    inside = (mask.detach() >= threshold).cpu().numpy()
    field = np.zeros(inside.shape, dtype=np.float64)
    for b in range(inside.shape[0]):
        if inside[b].any():
            field[b] = distance_transform_edt(~inside[b])
    return torch.from_numpy(field).to(device=mask.device, dtype=mask.dtype) * (2.0 / width)


def chamfer_consistency_loss(
    points: torch.Tensor, distance_field: torch.Tensor, *, reduction: str = "mean"
) -> torch.Tensor:
    r"""Every 2D point should lie on the silhouette: the mean distance field at the points.

    .. math::
        L = \frac1N \sum_i D(u_i)

    with :math:`D` the field of :func:`silhouette_distance_field`, sampled bilinearly at the
    points (``grid_sample``, ``align_corners=False``, so NDC pixel centres). Points outside
    the mask get the gradient of :math:`D`, which points away from the object, so descending
    it pulls them in. Points beyond the outermost pixel centres are sampled at the nearest
    point :math:`c` within them, plus the distance :math:`\|u - c\|` (same units), an upper
    bound on the distance that keeps pulling them in.

    All points count, visible or not: every vertex of the mesh projects inside the
    silhouette.

    Args:
        points: (B, N, 2) image points, NDC.
        distance_field: (B, H, W) fields from :func:`silhouette_distance_field`, on the device
            of ``points`` (any floating dtype; cast to that of ``points``).
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss, NDC units of the width.

    Note:
        A zero field (empty mask, or every point on the object) gives 0 with zero
        gradients.

    Example:
        >>> mask = torch.zeros(1, 8, 8)
        >>> mask[0, 2:6, 2:6] = 1.0
        >>> field = silhouette_distance_field(mask)
        >>> points = torch.tensor([[[0.0, 0.0], [0.75, 0.0]]], requires_grad=True)
        >>> loss = chamfer_consistency_loss(points, field)
        >>> loss
        tensor(0.1875, grad_fn=<MeanBackward0>)
        >>> loss.backward()
        >>> points.grad  # descent moves the outside point towards -x; the inside one stays
        tensor([[[0.0000, 0.0000],
                 [0.5000, 0.0000]]])
    """
    sizes = _check_points(points)
    field = _check_mask(distance_field, "distance_field", sizes, points, "points", high=None)
    check_reduction(reduction)
    height, width = field.shape[-2:]
    limit = points.new_tensor([1.0 - 1.0 / width, 1.0 - 1.0 / height])
    within = points.clamp(-limit, limit)
    sampled = F.grid_sample(
        field[:, None],
        within[:, :, None, :],
        mode="bilinear",
        padding_mode="border",
        align_corners=False,
    )[:, 0, :, 0]  # (B, N)
    excess = (points - within) * points.new_tensor([1.0, height / width])
    values = sampled + safe_sqrt((excess * excess).sum(-1))
    return reduce_loss(values.mean(-1), reduction)


def chamfer_coverage_loss(
    points: torch.Tensor,
    mask: torch.Tensor,
    *,
    num_samples: int | None = None,
    generator: torch.Generator | None = None,
    chunk_size: int = 4096,
    threshold: float = 0.5,
    reduction: str = "mean",
) -> torch.Tensor:
    r"""Every mask pixel should have a 2D point nearby: the mean distance from the mask pixels
    to their nearest point.

    .. math::
        L = \frac{1}{|M|} \sum_{p \in M} \min_i \|p - u_i\|

    over the pixel centres :math:`p` of the mask :math:`M` (``mask >= threshold``), or over
    ``num_samples`` of them drawn uniformly with replacement (an unbiased estimate of the same
    mean at a fixed cost). The nearest point is found without gradients, ``chunk_size`` pixels
    at a time, so memory stays at ``B * chunk_size * N`` numbers, by minimising
    :math:`\|u_i\|^2 - 2\, p \cdot u_i` (one batched matrix product); the distance to it is
    then recomputed from the difference, with gradients (the gradient of a minimum is that of
    its minimiser). Distances are in NDC units of the width (see the module docstring).

    Visibilities do not enter: every point, visible or not, projects inside the silhouette and
    may cover a pixel. Weighting a nearest-neighbour term by predicted visibilities would only
    reward raising the visibility of whichever point is nearest.

    Args:
        points: (B, N, 2) image points, NDC; N >= 1.
        mask: (B, H, W) masks in [0, 1], on the device of ``points``.
        num_samples: pixels sampled per mask; None uses every mask pixel.
        generator: the random generator of the sampling (on the device of ``mask``).
        chunk_size: pixels per chunk of the nearest-point search.
        threshold: pixels with ``mask >= threshold`` belong to the object.
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss, NDC units of the width.

    Raises:
        ValueError: ``num_samples`` or ``chunk_size`` is not a positive int, or N = 0.

    Note:
        An empty mask gives 0 with zero gradients. Without sampling, the number of pixels of
        the fullest mask is read from the device (one synchronisation). Where two points are
        nearly equidistant from a pixel (their squared distances within rounding, about
        ``eps`` for coordinates of order 1) either may be chosen, which changes that pixel's
        distance by at most about ``eps / d``.

    Example:
        >>> mask = torch.zeros(1, 4, 4)
        >>> mask[0, 1, 1] = 1.0  # one pixel, centre (-0.25, -0.25)
        >>> points = torch.tensor([[[-0.25, 0.25], [0.5, 0.5]]])
        >>> chamfer_coverage_loss(points, mask)
        tensor(0.5000)
    """
    sizes = _check_points(points)
    m = _check_mask(mask, "mask", sizes, points, "points")
    check_reduction(reduction)
    if num_samples is not None:
        _check_positive_int(num_samples, "num_samples")
    _check_positive_int(chunk_size, "chunk_size")
    batch, height, width = m.shape
    dtype, device = points.dtype, points.device
    inside = (m.detach() >= threshold).reshape(batch, height * width)
    if num_samples is None:
        counts = inside.sum(1)
        size = int(counts.max()) if batch else 0
        # mask pixels first, in raster order; the rest of each row is padding of weight 0
        order = torch.argsort((~inside).to(torch.uint8), dim=1, stable=True)[:, :size]
        weights = (torch.arange(size, device=device) < counts[:, None]).to(dtype)
    else:
        nonempty = inside.any(1, keepdim=True)
        probs = torch.where(nonempty, inside.to(dtype), torch.ones_like(inside, dtype=dtype))
        order = torch.multinomial(probs, num_samples, replacement=True, generator=generator)
        weights = nonempty.to(dtype).expand(batch, num_samples)
    aspect = points.new_tensor([1.0, height / width])
    rows, cols = order // width, order % width
    pixels = (
        torch.stack(
            ((2 * cols + 1).to(dtype) / width - 1.0, (2 * rows + 1).to(dtype) / height - 1.0), -1
        )
        * aspect
    )  # (B, P, 2)
    scaled = points * aspect
    nearest = torch.empty(order.shape, dtype=torch.int64, device=device)
    with torch.no_grad():
        reference = scaled.detach()
        norms = (reference * reference).sum(-1)[:, None, :]  # (B, 1, N)
        for start in range(0, order.shape[1], chunk_size):
            chunk = pixels[:, start : start + chunk_size]
            # |q - u|^2 - |q|^2 = |u|^2 - 2 q.u, whose minimum over u is the nearest point
            partial = torch.baddbmm(norms, chunk, reference.transpose(1, 2), alpha=-2.0)
            nearest[:, start : start + chunk_size] = partial.min(-1).indices
    matched = torch.gather(scaled, 1, nearest[..., None].expand(*nearest.shape, 2))
    residual = pixels - matched
    values = weighted_mean(safe_sqrt((residual * residual).sum(-1)), weights, dim=1)
    return reduce_loss(values, reduction)


def mask_loss(
    silhouette: torch.Tensor, mask: torch.Tensor, *, reduction: str = "mean"
) -> torch.Tensor:
    r"""The mean absolute difference between a rendered soft silhouette and the mask.

    .. math::
        L = \frac{1}{HW} \sum_p |S(p) - M(p)|

    Args:
        silhouette: (B, H, W) rendered soft silhouettes in [0, 1].
        mask: (B, H, W) masks in [0, 1], on the device of ``silhouette`` (cast to its dtype).
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss.

    Example:
        >>> mask_loss(torch.tensor([[[1.0, 0.5]]]), torch.tensor([[[1.0, 0.0]]]))
        tensor(0.2500)
    """
    sizes = check_tensor(silhouette, "silhouette", ("B", "H", "W"))
    check_values(silhouette, "silhouette", low=0.0, high=1.0)
    m = _check_mask(mask, "mask", sizes, silhouette, "silhouette")
    check_reduction(reduction)
    return reduce_loss((silhouette - m).abs().flatten(1).mean(-1), reduction)


def soft_iou_loss(
    silhouette: torch.Tensor, mask: torch.Tensor, *, reduction: str = "mean"
) -> torch.Tensor:
    r"""One minus the soft intersection over union of a rendered silhouette and the mask.

    .. math::
        L = 1 - \frac{\sum_p S(p)\, M(p)}{\sum_p \big(S(p) + M(p) - S(p)\, M(p)\big)}

    Args:
        silhouette: (B, H, W) rendered soft silhouettes in [0, 1].
        mask: (B, H, W) masks in [0, 1], on the device of ``silhouette`` (cast to its dtype).
        reduction: ``"none"`` (the (B,) values), ``"mean"`` or ``"sum"`` over the batch.

    Returns:
        (B,) or () loss in [0, 1].

    Note:
        Where both are empty (union 0) the loss is 0 with zero gradients. Against an empty
        mask any non-empty silhouette scores 1, with zero gradient (the intersection is 0
        whatever the silhouette); pair this loss with :func:`mask_loss` to shrink it.

    Example:
        >>> soft_iou_loss(torch.tensor([[[1.0, 1.0, 0.0]]]), torch.tensor([[[1.0, 0.0, 0.0]]]))
        tensor(0.5000)
    """
    sizes = check_tensor(silhouette, "silhouette", ("B", "H", "W"))
    check_values(silhouette, "silhouette", low=0.0, high=1.0)
    m = _check_mask(mask, "mask", sizes, silhouette, "silhouette")
    check_reduction(reduction)
    intersection = (silhouette * m).flatten(1).sum(-1)
    union = (silhouette + m - silhouette * m).flatten(1).sum(-1)
    empty = union <= 0
    safe = torch.where(empty, torch.ones_like(union), union)
    values = torch.where(empty, torch.zeros_like(union), 1.0 - intersection / safe)
    return reduce_loss(values, reduction)
