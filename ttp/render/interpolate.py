"""Per-vertex attributes to pixels with the barycentrics of :func:`~ttp.render.rasterize`."""

from __future__ import annotations

import torch

from ttp.geometry.validation import check_faces, check_tensor

from .rasterize import Fragments

__all__ = ["interpolate"]


def interpolate(
    fragments: Fragments, faces: torch.Tensor, attributes: torch.Tensor
) -> torch.Tensor:
    r"""Interpolate per-vertex attributes over the rasterised faces.

    .. math::

        A(p, k) = \sum_{j=0}^{2} \lambda_j(p, k)\, a_{F(p, k)_j}

    with :math:`F(p, k)` the k-th face at pixel :math:`p` and :math:`\lambda` its
    barycentrics. Differentiable in the attributes and, through the barycentrics, in the
    vertices that were rasterised.

    Args:
        fragments: the output of :func:`~ttp.render.rasterize` for these ``faces``.
        faces: (F, 3) int64, the faces that were rasterised.
        attributes: (B, N, C) or (N, C) per-vertex values (colours, 2D points, normals, ...).

    Returns:
        (B, H, W, K, C) interpolated values; zero on background.

    Example:
        >>> from ttp.render import rasterize
        >>> verts = torch.tensor([[[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [-1.0, 1.0, 0.0]]])
        >>> faces = torch.tensor([[0, 1, 2]])
        >>> fragments = rasterize(verts, faces, image_size=4)
        >>> colours = torch.eye(3)  # red, green, blue corners
        >>> interpolate(fragments, faces, colours)[0, 0, 0, 0]
        tensor([0.7500, 0.1250, 0.1250])
    """
    if not isinstance(fragments, Fragments):
        raise TypeError(f"fragments: expected Fragments, got {type(fragments).__name__}")
    batch = fragments.face_index.shape[0]
    if isinstance(attributes, torch.Tensor) and attributes.ndim == 2:
        attributes = attributes.expand(batch, *attributes.shape)
    sizes = check_tensor(attributes, "attributes", (batch, "N", None))
    check_faces(faces, sizes["N"])
    if attributes.device != fragments.face_index.device:
        raise TypeError(
            f"attributes: expected device {fragments.face_index.device}, got {attributes.device}"
        )
    face_index = fragments.face_index
    covered = face_index >= 0
    corner_verts = faces[face_index.clamp(min=0)]  # (B, H, W, K, 3)
    channels = attributes.shape[-1]
    flat = corner_verts.reshape(batch, -1)
    values = torch.gather(attributes, 1, flat[..., None].expand(-1, -1, channels))
    values = values.reshape(*corner_verts.shape, channels)
    # background barycentrics are zero, so the clamped index contributes nothing
    out = (fragments.barycentric[..., None] * values).sum(-2)
    return out * covered[..., None].to(out.dtype)
