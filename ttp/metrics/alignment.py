r"""Similarity (Umeyama) alignment of point sets in 3D and in 2D (with mirrors), and the vertex
error after it."""

from __future__ import annotations

from typing import NamedTuple

import torch

from ttp.geometry import check_tensor, check_values, nearest_rotation

__all__ = [
    "Similarity2D",
    "SimilarityAlignment",
    "aligned_vertex_error",
    "similarity_align",
    "similarity_align_2d",
]


class SimilarityAlignment(NamedTuple):
    """The best similarity transform of :func:`similarity_align` and the aligned points.

    A named tuple: it unpacks as ``aligned, scale, rotation, translation``.

    Attributes:
        aligned: (B, N, 3) ``scale * source @ rotation.T + translation``.
        scale: (B,) the scale (0 where the target has no spread).
        rotation: (B, 3, 3) the rotation in SO(3), acting on column vectors.
        translation: (B, 3) the translation.
    """

    aligned: torch.Tensor
    scale: torch.Tensor
    rotation: torch.Tensor
    translation: torch.Tensor


def _check_pair(
    source: torch.Tensor, target: torch.Tensor, names: tuple[str, str]
) -> dict[str, int]:
    sizes = check_tensor(source, names[0], ("B", "N", 3))
    check_tensor(target, names[1], ("B", "N", 3), sizes=sizes)
    check_values(source, names[0])  # a NaN would fail deep inside the SVD
    check_values(target, names[1])
    if target.dtype != source.dtype:
        raise TypeError(
            f"{names[1]}: expected dtype {source.dtype} like {names[0]}, got {target.dtype}"
        )
    return sizes


def _similarity(source: torch.Tensor, target: torch.Tensor, w: torch.Tensor) -> SimilarityAlignment:
    eps = torch.finfo(source.dtype).eps
    total = w.sum(dim=1)  # (B,)
    total = torch.where(total > 0, total, torch.ones_like(total))
    p = w / total[:, None]  # (B, N) normalised weights
    mu_x = torch.einsum("bn,bnd->bd", p, source)  # (B, 3)
    mu_y = torch.einsum("bn,bnd->bd", p, target)
    xc = source - mu_x[:, None]
    yc = target - mu_y[:, None]
    var_x = torch.einsum("bn,bnd->b", p, xc * xc)  # (B,)
    size_x = torch.einsum("bn,bnd->b", p, source * source)  # (B,) mean squared norm
    flat = var_x <= (8.0 * eps) ** 2 * size_x
    cross = torch.einsum("bn,bni,bnj->bij", p, yc, xc)  # (B, 3, 3)
    rotation = nearest_rotation(cross)  # (B, 3, 3)
    trace = (rotation * cross).sum(dim=(1, 2))  # (B,) tr(D S) = tr(R^T Sigma)
    safe_var = torch.where(flat, torch.ones_like(var_x), var_x)
    scale = torch.where(flat, torch.ones_like(var_x), trace / safe_var)  # (B,)
    aligned = scale[:, None, None] * (xc @ rotation.transpose(1, 2)) + mu_y[:, None]
    translation = mu_y - scale[:, None] * torch.einsum("bij,bj->bi", rotation, mu_x)
    return SimilarityAlignment(aligned, scale, rotation, translation)


def similarity_align(
    source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> SimilarityAlignment:
    r"""The similarity transform that best maps ``source`` onto ``target``, per batch element.

    .. math::
        (s^*, R^*, t^*) = \arg\min_{s > 0,\; R \in SO(3),\; t}
        \sum_i w_i \, \| s\, R\, x_i + t - y_i \|^2

    in closed form (Umeyama, *Least-squares estimation of transformation parameters between
    two point patterns*, TPAMI 1991): with weighted means :math:`\mu_x, \mu_y`, the centred
    points :math:`\tilde x_i, \tilde y_i`, the spread
    :math:`\sigma_x^2 = \sum_i w_i \|\tilde x_i\|^2 / \sum_i w_i` and the cross-covariance
    :math:`\Sigma = \sum_i w_i \tilde y_i \tilde x_i^\top / \sum_i w_i = U D V^\top`,

    .. math::
        R^* = U S V^\top,\quad S = \operatorname{diag}(1, 1, \det U V^\top),\quad
        s^* = \operatorname{tr}(D S) / \sigma_x^2,\quad t^* = \mu_y - s^* R^* \mu_x .

    Reflections are excluded (:math:`\det R^* = +1`). Everything is differentiable; the
    rotation's backward is written out so that it stays finite where :math:`\Sigma` is
    singular.

    Args:
        source: (B, N, 3) points to align.
        target: (B, N, 3) points to align to, the dtype of ``source``.
        weights: (B, N) non-negative weights, or None for all ones.

    Returns:
        A :class:`SimilarityAlignment` (unpacks as ``aligned, scale, rotation,
        translation``): aligned (B, N, 3), scale (B,), rotation (B, 3, 3), translation (B, 3).

    Raises:
        TypeError: a non-tensor, a non-floating dtype, or differing dtypes.
        ShapeError: the shapes do not match.

    Note:
        A source with no spread (all weighted points equal: :math:`\sigma_x^2 \le
        (8\varepsilon)^2` times its mean squared norm) has no scale or rotation; it gets
        scale 1 and the SVD's rotation (the identity for a zero :math:`\Sigma`), so the
        aligned points all sit at the target's centroid. A target with no spread gives scale
        0. Zero total weight is treated as all points equal to 0. The values and the
        gradients are finite in all these cases.

    Example:
        >>> from ttp.geometry import so3_exp
        >>> x = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]]])
        >>> R = so3_exp(torch.tensor([[0.0, 0.0, 0.5]]))
        >>> y = 2.0 * x @ R.transpose(-1, -2) + torch.tensor([1.0, 2.0, 3.0])
        >>> aligned, scale, rotation, translation = similarity_align(x, y)
        >>> scale, translation
        (tensor([2.0000]), tensor([[1.0000, 2.0000, 3.0000]]))
        >>> torch.allclose(rotation, R, atol=1e-6), torch.allclose(aligned, y, atol=1e-5)
        (True, True)
    """
    sizes = _check_pair(source, target, ("source", "target"))
    if weights is None:
        weights = torch.ones(source.shape[:2], dtype=source.dtype, device=source.device)
    else:
        check_tensor(weights, "weights", ("B", "N"), sizes=sizes)
        if weights.dtype != source.dtype:
            raise TypeError(
                f"weights: expected dtype {source.dtype} like source, got {weights.dtype}"
            )
    return _similarity(source, target, weights)


def aligned_vertex_error(
    verts: torch.Tensor, target: torch.Tensor, unit: float | torch.Tensor | None = None
) -> torch.Tensor:
    r"""Mean vertex distance after the best similarity alignment (Procrustes-aligned error).

    .. math::
        e = \frac{1}{N u} \sum_{i=1}^{N} \| s^* R^* x_i + t^* - y_i \|

    with :math:`(s^*, R^*, t^*)` of :func:`similarity_align` (rotation, translation and scale
    removed, no reflection), the error of a shape reconstruction up to the similarity that a
    monocular observer cannot recover, as in the per-vertex 3D errors of the deformable-shape
    literature. :math:`u` is an optional unit, e.g. the template's RMS radius
    (``template.square().sum(-1).mean().sqrt()``, 1 for a normalised template), so that
    errors are comparable across categories.

    Args:
        verts: (B, N, 3) predicted vertices.
        target: (B, N, 3) ground-truth vertices in correspondence, the dtype of ``verts``.
        unit: None (no division), a positive float, or a tensor of shape () or (B,).

    Returns:
        (B,) the mean aligned vertex distance, in units of ``unit``.

    Raises:
        TypeError: a non-tensor, a non-floating dtype, or differing dtypes.
        ShapeError: the shapes do not match.

    Note:
        Degenerate inputs (all vertices equal) are handled as in :func:`similarity_align`;
        where a distance is exactly 0 (a perfect alignment) its gradient is the zero
        subgradient, so the error and its gradients are finite everywhere.

    Example:
        >>> x = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]]])
        >>> aligned_vertex_error(3.0 * x + 1.0, x)
        tensor([0.])
    """
    sizes = _check_pair(verts, target, ("verts", "target"))
    if unit is not None and isinstance(unit, torch.Tensor):
        if unit.dim() == 0:
            unit = unit.expand(sizes["B"])
        check_tensor(unit, "unit", ("B",), sizes=sizes)
        if unit.dtype != verts.dtype:
            raise TypeError(f"unit: expected dtype {verts.dtype} like verts, got {unit.dtype}")
    elif unit is not None and (not isinstance(unit, (int, float)) or isinstance(unit, bool)):
        raise TypeError(f"unit: expected a float, a tensor or None, got {type(unit).__name__}")
    ones = torch.ones(verts.shape[:2], dtype=verts.dtype, device=verts.device)
    aligned = _similarity(verts, target, ones).aligned
    error = (aligned - target).norm(dim=-1).mean(dim=1)  # (B,)
    return error if unit is None else error / unit


class Similarity2D(NamedTuple):
    r"""A 2D similarity, possibly mirrored, on points as complex numbers:
    :math:`y = a\, x' + \mu_y` with :math:`x' = x - \mu_x`, or its conjugate when mirrored.

    Attributes:
        a: (B,) complex: scale and rotation.
        mirror: (B,) bool: the source is mirrored (x conjugated) first.
        mu_x: (B, 2) the source centroid.
        mu_y: (B, 2) the target centroid.
    """

    a: torch.Tensor
    mirror: torch.Tensor
    mu_x: torch.Tensor
    mu_y: torch.Tensor

    def apply(self, points: torch.Tensor) -> torch.Tensor:
        """(B, M, 2) the points mapped by the similarity."""
        x = torch.view_as_complex((points - self.mu_x[:, None]).contiguous())
        x = torch.where(self.mirror[:, None], x.conj(), x)
        return torch.view_as_real(self.a[:, None] * x) + self.mu_y[:, None]


def similarity_align_2d(
    source: torch.Tensor,
    target: torch.Tensor,
    weights: torch.Tensor | None = None,
    *,
    allow_mirror: bool = False,
) -> Similarity2D:
    r"""The 2D similarity that best maps ``source`` onto ``target`` (weighted least squares),
    in closed form on complex numbers.

    With weighted centroids removed, :math:`\min_a \sum_i w_i |a x_i - y_i|^2` is solved by
    :math:`a = \sum_i w_i \bar x_i y_i / \sum_i w_i |x_i|^2` (scale :math:`|a|`, rotation
    :math:`\arg a`); with ``allow_mirror`` the mirrored source (:math:`\bar x_i`) is fitted too
    and the better of the two kept (the larger :math:`|\sum_i w_i \bar x_i y_i|`).

    Args:
        source: (B, N, 2) points.
        target: (B, N, 2) points, the dtype of ``source``.
        weights: (B, N) non-negative weights (0 for missing points), or None for ones.
        allow_mirror: also consider mirror images.

    Returns:
        :class:`Similarity2D`; ``.apply(points)`` maps points of the source frame.

    Example:
        >>> x = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]]])
        >>> y = 2 * x[..., [1, 0]] + 1  # x and y swapped: a mirror image, scaled and moved
        >>> fit = similarity_align_2d(x, y, allow_mirror=True)
        >>> bool(fit.mirror), torch.allclose(fit.apply(x), y)
        (True, True)
    """
    sizes = check_tensor(source, "source", ("B", "N", 2))
    check_tensor(target, "target", ("B", "N", 2), sizes=sizes)
    if weights is None:
        weights = source.new_ones(source.shape[:2])
    check_tensor(weights, "weights", ("B", "N"), sizes=sizes)
    tiny = torch.finfo(weights.dtype).tiny
    total = weights.sum(-1, keepdim=True).clamp(min=tiny)
    mu_x = (weights[..., None] * source).sum(1) / total
    mu_y = (weights[..., None] * target).sum(1) / total
    x = torch.view_as_complex((source - mu_x[:, None]).contiguous())
    y = torch.view_as_complex((target - mu_y[:, None]).contiguous())
    den = (weights * x.abs() ** 2).sum(-1).clamp(min=tiny)
    direct = (weights * x.conj() * y).sum(-1)  # residual sum w|y|^2 - |direct|^2 / den
    mirrored = (weights * x * y).sum(-1)
    use = (mirrored.abs() > direct.abs()) & allow_mirror
    return Similarity2D(torch.where(use, mirrored, direct) / den, use, mu_x, mu_y)
