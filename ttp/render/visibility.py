"""Which vertices the camera sees: an exact depth test at each vertex's own image position
(:func:`vertex_visibility`), and the z-buffer's pixel-centre reading (:func:`visible_vertices`)."""

from __future__ import annotations

import torch

from ._candidates import (
    bbox_candidates,
    check_mesh_batch,
    face_corners,
    image_hw,
    renderable_faces,
)
from .rasterize import Fragments

__all__ = ["vertex_visibility", "visible_vertices"]


def vertex_visibility(
    verts: torch.Tensor,
    faces: torch.Tensor,
    image_size: int | tuple[int, int],
    *,
    depth_tolerance: float | None = None,
    closed: bool = False,
    check: bool = True,
) -> torch.Tensor:
    r"""Visibility of every vertex: no other surface in front of it at its own image position.

    Vertex :math:`i` at :math:`(x_i, y_i, z_i)` is hidden when a face that does not have it as
    a corner covers the point :math:`(x_i, y_i)` at a depth :math:`z < z_i - \tau`. This is the
    z-buffer test of TTP's visibility target evaluated exactly at the vertex rather than at
    the nearest pixel centre, which is what ray casting towards the camera computes: a
    z-buffer read at a pixel centre up to half a pixel away needs a depth tolerance that
    either lets thin occluders (wings, ears) through or hides vertices on steep surfaces,
    and on the bird template it disagreed with ray casting on about 6% of the vertices. The
    faces around the vertex are left out because they only touch the line of sight at the
    vertex. Vertices projecting outside the image are not visible.

    The test bins by pixels like the rasteriser: each face lists the pixel squares its bounding
    box meets, each pixel the vertices inside it, and only those (face, vertex) pairs are
    tested, so ``image_size`` sets the bins (and the image bounds), not the accuracy.

    Args:
        verts: (B, N, 3) vertices in NDC (x right, y down, z depth, nearer is smaller), or
            (N, 3) for one mesh (the result then has no batch dimension).
        faces: (F, 3) int64 faces.
        image_size: ``S`` or ``(H, W)``: the image whose bounds count as visible.
        depth_tolerance: :math:`\tau`, in NDC depth units; ``None`` for a thousandth of a
            pixel width, :math:`10^{-3} \cdot 2 / \min(H, W)`.
        closed: the meshes are closed (watertight, outward faces): only faces facing the
            camera can occlude, since a line of sight enters the solid through one before it
            meets anything behind, so back faces are skipped (about half the work, the same
            answer).
        check: refuse NaN or infinite vertices (a ValueError naming ``verts``); False skips
            the check (one reduction) and tests what is finite (see the note).

    Returns:
        (B, N) bool ((N,) for one mesh).

    Note:
        Not differentiable (a boolean); it is the target of the visibility loss. Faces of zero
        screen area hide nothing; with ``check=False``, faces with a non-finite corner hide
        nothing either and a vertex with a non-finite coordinate is not visible.

    Example:
        >>> verts = torch.tensor([[[-0.9, -0.9, 0.0], [0.9, -0.9, 0.0], [-0.9, 0.9, 0.0],
        ...                        [-0.3, -0.3, 1.0]]])  # a fourth vertex behind the face
        >>> faces = torch.tensor([[0, 1, 2]])
        >>> vertex_visibility(verts, faces, image_size=32)
        tensor([[ True,  True,  True, False]])
    """
    if isinstance(verts, torch.Tensor) and verts.ndim == 2:
        return vertex_visibility(
            verts[None],
            faces,
            image_size,
            depth_tolerance=depth_tolerance,
            closed=closed,
            check=check,
        )[0]
    check_mesh_batch(verts, faces, check=check)
    height, width = image_hw(image_size)
    if depth_tolerance is None:
        depth_tolerance = 1e-3 * 2 / min(height, width)
    elif isinstance(depth_tolerance, bool) or not isinstance(depth_tolerance, (int, float)):
        raise TypeError(f"depth_tolerance: expected a number or None, got {depth_tolerance!r}")
    elif not depth_tolerance >= 0:
        raise ValueError(f"depth_tolerance: expected a non-negative number, got {depth_tolerance}")
    with torch.no_grad():
        return _visible(verts.detach(), faces, height, width, depth_tolerance, closed)


def _visible(
    verts: torch.Tensor,
    faces: torch.Tensor,
    height: int,
    width: int,
    tolerance: float,
    closed: bool,
) -> torch.Tensor:
    batch, num_verts = verts.shape[:2]
    num_faces = faces.shape[0]
    x, y, z = verts.unbind(-1)
    inside = (x.abs() <= 1) & (y.abs() <= 1) & torch.isfinite(z)
    # the pixel whose square holds each vertex (the right/bottom image edge joins the last one)
    col = torch.where(inside, (x + 1) * (width / 2), torch.zeros_like(x)).long().clamp(0, width - 1)
    row = torch.where(inside, (y + 1) * (height / 2), torch.zeros_like(y)).long()
    row = row.clamp(0, height - 1)
    batch_idx = torch.arange(batch, device=verts.device)[:, None]
    pixel = ((batch_idx * height + row) * width + col)[inside]
    vertex = torch.arange(batch * num_verts, device=verts.device).reshape(batch, num_verts)[inside]
    if num_faces == 0 or vertex.numel() == 0:
        return inside

    # vertices grouped by pixel
    order = torch.argsort(pixel, stable=True)
    pixel, vertex = pixel[order], vertex[order]
    per_pixel = torch.bincount(pixel, minlength=batch * height * width)
    first = torch.cumsum(per_pixel, 0) - per_pixel

    # (face, pixel) pairs for every pixel square a face's box meets, then (face, vertex) pairs
    corners = face_corners(verts, faces)
    area2, keep = renderable_faces(corners, cull_backfaces=closed)
    cand = bbox_candidates(corners, keep, height, width, squares=True)
    count = per_pixel[cand.pixel]
    face = torch.repeat_interleave(cand.face, count)
    start = torch.repeat_interleave(first[cand.pixel] - (torch.cumsum(count, 0) - count), count)
    vertex = vertex[start + torch.arange(face.numel(), device=face.device)]

    fc = corners.reshape(batch * num_faces, 9).index_select(0, face)
    point = verts.reshape(batch * num_verts, 3).index_select(0, vertex)
    px, py, pz = point.unbind(-1)
    ax, ay, az = fc[:, 0] - px, fc[:, 1] - py, fc[:, 2]
    bx, by, bz = fc[:, 3] - px, fc[:, 4] - py, fc[:, 5]
    cx, cy, cz = fc[:, 6] - px, fc[:, 7] - py, fc[:, 8]
    w0, w1, w2 = bx * cy - by * cx, cx * ay - cy * ax, ax * by - ay * bx
    a2 = area2.reshape(-1).index_select(0, face)
    sign = torch.sign(a2)
    covers = (w0 * sign >= 0) & (w1 * sign >= 0) & (w2 * sign >= 0)
    depth = (w0 * az + w1 * bz + w2 * cz) / a2
    occluded = covers & (depth < pz - tolerance)
    face, vertex = face[occluded], vertex[occluded]
    # a face with the vertex as a corner meets the line of sight only at the vertex itself
    incident = (faces[face % num_faces] == (vertex % num_verts)[:, None]).any(-1)
    hidden = torch.zeros(batch * num_verts, dtype=torch.bool, device=verts.device)
    hidden[vertex[~incident]] = True
    return inside & ~hidden.reshape(batch, num_verts)


def visible_vertices(fragments: Fragments, faces: torch.Tensor, num_verts: int) -> torch.Tensor:
    """The vertices of the faces the z-buffer shows: TTP's visibility target.

    A vertex is visible when a face it belongs to is the nearest face at some pixel centre
    (the original code's ``vis_loss``). It costs a scatter over the pixels, against
    :func:`~ttp.render.vertex_visibility`'s exact test at every vertex; at low render
    resolutions a face smaller than a pixel may cover no centre, and its vertices count as
    hidden unless another face shows them.

    Args:
        fragments: :func:`~ttp.render.rasterize` output (its first layer is used).
        faces: (F, 3) int64 faces.
        num_verts: N.

    Returns:
        (B, N) bool.

    Example:
        >>> from ttp.render import rasterize
        >>> verts = torch.tensor([[[-0.9, -0.9, 0.0], [0.9, -0.9, 0.0], [-0.9, 0.9, 0.0],
        ...                        [0.5, 0.5, 0.0]]])
        >>> faces = torch.tensor([[0, 1, 2]])
        >>> visible_vertices(rasterize(verts, faces, 8), faces, 4)
        tensor([[ True,  True,  True, False]])
    """
    face = fragments.face_index[..., 0].flatten(1)  # (B, HW)
    batch, pixels = face.shape
    shown = (face >= 0).repeat_interleave(3, dim=1)  # (B, 3 HW)
    corners = faces.to(face.device)[face.clamp(min=0)].flatten(1)  # (B, 3 HW)
    rows = torch.arange(batch, device=face.device)[:, None].expand(batch, 3 * pixels)
    visible = torch.zeros(batch, num_verts, dtype=torch.bool, device=face.device)
    visible[rows[shown], corners[shown]] = True
    return visible
