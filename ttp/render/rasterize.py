"""Hard rasterisation: which faces cover each pixel centre, nearest first, with barycentrics."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ._candidates import (
    check_mesh_batch,
    edge_functions,
    face_corners,
    image_hw,
    renderable_faces,
    row_candidates,
    signed_area2,
)

__all__ = ["Fragments", "rasterize"]


@dataclass(frozen=True)
class Fragments:
    """The output of :func:`rasterize`: per pixel, the ``K`` nearest faces covering its centre.

    Attributes:
        face_index: (B, H, W, K) int64 index into ``faces``, ``-1`` where fewer than ``k + 1``
            faces cover the pixel (background).
        barycentric: (B, H, W, K, 3) barycentric coordinates of the pixel centre in that face,
            differentiable with respect to the vertices; zero on background.
        depth: (B, H, W, K) interpolated depth ``z`` (smaller is nearer), differentiable;
            ``inf`` on background.
    """

    face_index: torch.Tensor
    barycentric: torch.Tensor
    depth: torch.Tensor

    @property
    def foreground(self) -> torch.Tensor:
        """(B, H, W) bool, pixels covered by at least one face (the hard silhouette)."""
        return self.face_index[..., 0] >= 0

    @property
    def faces_per_pixel(self) -> int:
        """``K``, the number of layers."""
        return self.face_index.shape[-1]


def rasterize(
    verts: torch.Tensor,
    faces: torch.Tensor,
    image_size: int | tuple[int, int],
    faces_per_pixel: int = 1,
    *,
    cull_backfaces: bool = False,
    check: bool = True,
) -> Fragments:
    r"""Rasterise triangle meshes already projected to NDC, nearest face first.

    A face covers a pixel when the pixel centre ((2j + 1) / W - 1, (2i + 1) / H - 1), the
    ``grid_sample(align_corners=False)`` convention) lies inside it or on its boundary, with
    barycentrics from the edge functions

    .. math::

        \lambda_0 = \frac{(b - p) \times (c - p)}{(b - a) \times (c - a)},\quad
        \lambda_1 = \frac{(c - p) \times (a - p)}{(b - a) \times (c - a)},\quad
        \lambda_2 = \frac{(a - p) \times (b - p)}{(b - a) \times (c - a)},

    all non-negative inside. Depth is interpolated linearly, :math:`z = \sum_i \lambda_i z_i`,
    which is exact under the weak-perspective (affine) camera. The ``K`` covering faces of
    smallest depth are kept per pixel; equal depths are ordered by face index. Only the (face,
    pixel) pairs inside each face's bounding box are ever formed (see the module
    ``ttp.render._candidates``), so cost follows the covered area.

    Args:
        verts: (B, N, 3) vertices in NDC: x right, y down, z the depth (the camera looks
            along +z).
        faces: (F, 3) int64 vertex indices, shared by the batch.
        image_size: ``S`` for ``S x S`` images, or ``(H, W)``.
        faces_per_pixel: ``K >= 1``, how many covering faces to keep per pixel.
        cull_backfaces: skip faces whose outward side (counter-clockwise seen from outside)
            points away from the camera.
        check: refuse NaN or infinite vertices (a ValueError naming ``verts``); False skips
            the check (one reduction) and renders what is finite (see the note).

    Returns:
        :class:`Fragments` with ``face_index (B, H, W, K)``, ``barycentric (B, H, W, K, 3)``
        and ``depth (B, H, W, K)``.

    Note:
        Faces of zero screen area (collapsed, or seen exactly edge-on) and, with
        ``check=False``, faces with a non-finite vertex cover no pixel, so no barycentric is
        ever divided by zero. Faces outside the image simply produce no pairs. Gradients
        reach ``verts`` through the barycentrics and depth of the kept faces; which face wins
        a pixel is piecewise constant and has no gradient (use
        :func:`~ttp.render.soft_silhouette` for that).

    Example:
        >>> verts = torch.tensor([[[-1.0, -1.0, 0.5], [1.0, -1.0, 0.5], [-1.0, 1.0, 0.5]]])
        >>> faces = torch.tensor([[0, 1, 2]])
        >>> fragments = rasterize(verts, faces, image_size=4)
        >>> fragments.face_index[0, ..., 0]  # centres on the hypotenuse are covered
        tensor([[ 0,  0,  0,  0],
                [ 0,  0,  0, -1],
                [ 0,  0, -1, -1],
                [ 0, -1, -1, -1]])
        >>> fragments.barycentric[0, 0, 0, 0]
        tensor([0.7500, 0.1250, 0.1250])
    """
    check_mesh_batch(verts, faces, check=check)
    height, width = image_hw(image_size)
    if isinstance(faces_per_pixel, bool) or not isinstance(faces_per_pixel, int):
        raise TypeError(f"faces_per_pixel: expected an int, got {faces_per_pixel!r}")
    if faces_per_pixel < 1:
        raise ValueError(f"faces_per_pixel: expected K >= 1, got {faces_per_pixel}")
    batch, num_faces, k = verts.shape[0], faces.shape[0], faces_per_pixel
    num_pixels = batch * height * width

    corners = face_corners(verts, faces)  # (B, F, 3, 3)
    area2, keep = renderable_faces(corners, cull_backfaces)
    flat_corners = corners.reshape(batch * num_faces, 9)
    flat_area2 = area2.reshape(-1)

    with torch.no_grad():
        cand = row_candidates(corners, keep, height, width)
        flat_xy = flat_corners.detach().view(-1, 3, 3)[..., :2].reshape(-1, 6)
        w0, w1, w2 = edge_functions(
            flat_xy.index_select(0, cand.face).view(-1, 3, 2), cand.x, cand.y
        )
        # inside (or on an edge): the three edge functions share the area's sign or are zero
        sign = torch.sign(flat_area2.detach().index_select(0, cand.face))
        smallest = torch.minimum(torch.minimum(w0 * sign, w1 * sign), w2 * sign)
        inside = (smallest >= 0).nonzero().squeeze(1)
        face, pixel = cand.face.index_select(0, inside), cand.pixel.index_select(0, inside)
        x, y = cand.x.index_select(0, inside), cand.y.index_select(0, inside)
        fc = flat_corners.detach().index_select(0, face).view(-1, 3, 3)
        _, depth = _barycentric_depth(fc, x, y, flat_area2.detach().index_select(0, face))
        layer, kept = _nearest_layers(pixel, depth, face, num_pixels, k)
        kept = kept.nonzero().squeeze(1)
        face, pixel, layer = (t.index_select(0, kept) for t in (face, pixel, layer))
        x, y = x.index_select(0, kept), y.index_select(0, kept)

    # the kept pairs again, now with gradients to the vertices; the area is recomputed from the
    # kept corners, so no gradient passes through faces with a non-finite corner (0 * nan)
    kept_corners = flat_corners.index_select(0, face).view(-1, 3, 3)
    bary, z = _barycentric_depth(kept_corners, x, y, signed_area2(kept_corners))

    slot = pixel * k + layer
    face_index = torch.full((num_pixels * k,), -1, dtype=torch.int64, device=verts.device)
    face_index[slot] = face % num_faces
    # in place into fresh tensors (autograd records the puts): no copy of the full maps
    barycentric = verts.new_zeros(num_pixels * k, 3).index_put_((slot,), bary)
    depth_map = verts.new_full((num_pixels * k,), float("inf")).index_put_((slot,), z)
    shape = (batch, height, width, k)
    return Fragments(
        face_index.reshape(shape), barycentric.reshape(*shape, 3), depth_map.reshape(shape)
    )


def _barycentric_depth(
    corners: torch.Tensor, x: torch.Tensor, y: torch.Tensor, area2: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(M, 3)`` barycentrics and ``(M,)`` depths of points in faces ``corners (M, 3, 3)``."""
    w0, w1, w2 = edge_functions(corners[..., :2], x, y)
    bary = torch.stack((w0 / area2, w1 / area2, w2 / area2), dim=-1)
    return bary, (bary * corners[..., 2]).sum(-1)


def _nearest_layers(
    pixel: torch.Tensor, depth: torch.Tensor, face: torch.Tensor, num_pixels: int, k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rank of each covering pair among its pixel's pairs by (depth, face), and ``rank < k``."""
    if k == 1:
        # one layer: a depth minimum then a face minimum among the ties, no sort needed
        best = torch.full((num_pixels,), float("inf"), dtype=depth.dtype, device=depth.device)
        best = best.scatter_reduce(0, pixel, depth, reduce="amin")
        tie = (depth == best.index_select(0, pixel)).nonzero().squeeze(1)
        tie_pixel, tie_face = pixel.index_select(0, tie), face.index_select(0, tie)
        big = torch.iinfo(torch.int64).max
        first = torch.full((num_pixels,), big, dtype=torch.int64, device=face.device)
        first = first.scatter_reduce(0, tie_pixel, tie_face, reduce="amin")
        kept = torch.zeros_like(pixel, dtype=torch.bool)
        kept[tie] = tie_face == first.index_select(0, tie_pixel)
        return torch.zeros_like(pixel), kept
    # pairs are generated in face order; two stable sorts give (pixel, depth, face) order
    order = torch.sort(depth, stable=True).indices
    order = order[torch.sort(pixel[order], stable=True).indices]
    sorted_pixel = pixel[order]
    position = torch.arange(pixel.numel(), device=pixel.device)
    is_start = torch.ones_like(sorted_pixel, dtype=torch.bool)
    is_start[1:] = sorted_pixel[1:] != sorted_pixel[:-1]
    group_start = torch.cummax(torch.where(is_start, position, 0), dim=0).values
    rank = torch.empty_like(position)
    rank[order] = position - group_start
    return rank, rank < k
