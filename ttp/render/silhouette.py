"""Soft silhouettes: SoftRas / PyTorch3D sigmoid coverage, aggregated over every nearby face."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ._candidates import (
    RowChunks,
    check_mesh_batch,
    face_corners,
    image_hw,
    renderable_faces,
    row_chunks,
)

__all__ = ["soft_silhouette"]

#: pixels per row chunk: longer chunks mean fewer per-chunk terms but more padding
_CHUNK = 8


def soft_silhouette(
    verts: torch.Tensor,
    faces: torch.Tensor,
    image_size: int | tuple[int, int],
    sigma: float = 1e-4,
    *,
    min_probability: float = 1e-4,
    cull_backfaces: bool = False,
    check: bool = True,
) -> torch.Tensor:
    r"""Differentiable silhouette of meshes projected to NDC, in [0, 1].

    Each face :math:`f` covers pixel centre :math:`p` with probability
    :math:`D_f(p) = \operatorname{sigmoid}(-\delta_f(p) / \sigma)`, where :math:`\delta_f(p)` is
    the signed squared distance from :math:`p` to the triangle's boundary (negative inside),
    and the faces combine as independent events (Liu et al., *Soft Rasterizer*, ICCV 2019;
    PyTorch3D's ``SoftSilhouetteShader``):

    .. math::

        S(p) = 1 - \prod_f \bigl(1 - D_f(p)\bigr)
             = 1 - \exp\Bigl(-\sum_f \operatorname{softplus}(-\delta_f(p) / \sigma)\Bigr).

    The second form is how it is computed: a sum of softplus terms, stable for any
    :math:`\delta`, with no product of many factors near one. Faces with
    :math:`D_f(p) < ` ``min_probability`` are left out, that is pixels farther than
    :math:`\sqrt{\sigma \log(1 / p_{\min} - 1)}` outside a face (PyTorch3D's ``blur_radius``
    with the same ``sigma``), so only pairs within each face's grown bounding box are formed.
    PyTorch3D keeps only the ``faces_per_pixel`` nearest faces; this sums over all faces in
    that radius, which is PyTorch3D's value with ``faces_per_pixel`` large enough.

    Args:
        verts: (B, N, 3) vertices in NDC (x right, y down, z depth; depth is not used), or
            (N, 3) for one mesh (the silhouette then has no batch dimension).
        faces: (F, 3) int64 vertex indices.
        image_size: ``S`` or ``(H, W)``.
        sigma: sharpness, in squared NDC units; smaller is sharper (at 128 px one pixel is
            ``(2 / 128)^2 = 2.4e-4``).
        min_probability: coverage below which a face is ignored at a pixel, in (0, 0.5).
        cull_backfaces: ignore faces pointing away from the camera (for closed meshes the
            silhouette is the same and half the work).
        check: refuse NaN or infinite vertices (a ValueError naming ``verts``); False skips
            the check (one reduction) and renders what is finite (see the note).

    Returns:
        (B, H, W) soft silhouette; gradients reach every vertex of a face within the radius.

    Note:
        Zero-area faces (collapsed or edge-on) and, with ``check=False``, faces with
        non-finite vertices are skipped,
        so there is no division by a zero area; an edge of zero length is measured as a point.
        As ``sigma -> 0`` the silhouette tends to the hard one of :func:`~ttp.render.rasterize`
        (pixel centres inside or on a face).

    Example:
        >>> verts = torch.tensor([[[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, 0.5, 0.0]]])
        >>> faces = torch.tensor([[0, 1, 2]])
        >>> silhouette = soft_silhouette(verts, faces, image_size=8, sigma=1e-3)
        >>> silhouette.shape
        torch.Size([1, 8, 8])
        >>> round(silhouette[0, 2, 2].item(), 3), round(silhouette[0, 7, 7].item(), 3)
        (1.0, 0.0)
    """
    if isinstance(verts, torch.Tensor) and verts.ndim == 2:
        return soft_silhouette(
            verts[None],
            faces,
            image_size,
            sigma,
            min_probability=min_probability,
            cull_backfaces=cull_backfaces,
            check=check,
        )[0]
    check_mesh_batch(verts, faces, check=check)
    height, width = image_hw(image_size)
    if isinstance(sigma, bool) or not isinstance(sigma, (int, float)):
        raise TypeError(f"sigma: expected a number, got {sigma!r}")
    if not sigma > 0:
        raise ValueError(f"sigma: expected a positive number, got {sigma!r}")
    if not (isinstance(min_probability, float) and 0 < min_probability < 0.5):
        raise ValueError(f"min_probability: expected a float in (0, 0.5), got {min_probability!r}")
    batch, num_faces = verts.shape[0], faces.shape[0]
    radius2 = sigma * math.log(1 / min_probability - 1)

    corners = face_corners(verts, faces)
    area2, keep = renderable_faces(corners, cull_backfaces)
    chunks = row_chunks(corners, keep, height, width, math.sqrt(radius2), _CHUNK)
    flat_xy = corners[..., :2].reshape(batch * num_faces, 6)
    sign = torch.sign(area2.detach()).reshape(-1)
    log_uncovered = _SoftCoverage.apply(
        flat_xy, sign, chunks, 2 / width, sigma, radius2, batch * height
    )
    log_uncovered = log_uncovered.view(batch, height, chunks.pitch)[..., :width]
    return -torch.expm1(-log_uncovered)


class _Edges(NamedTuple):
    """Per-chunk terms of the three edges ``i -> i + 1`` of each chunk's face, each (3, C):
    the edge's start relative to the chunk's first pixel centre (``rel_x``, ``rel_y``), the
    edge (``ex``, ``ey``), the nearest point's parameter on the edge's line at pixel ``j``,
    ``t0 + t1 j``, and the edge function, ``w0 + w1 j``, signed to be <= 0 inside."""

    rel_x: torch.Tensor
    rel_y: torch.Tensor
    ex: torch.Tensor
    ey: torch.Tensor
    t0: torch.Tensor
    t1: torch.Tensor
    w0: torch.Tensor
    w1: torch.Tensor


def _edges(flat_xy: torch.Tensor, sign: torch.Tensor, chunks: RowChunks, step: float) -> _Edges:
    # Per face (far fewer than chunks): the terms that do not depend on where a chunk starts,
    # and the coefficients of those that do, which are affine in the chunk's first pixel p0:
    # t0 = -((u - p0) . e) / |e|^2 and (u - p0) x (v - p0) = u x v + p0_y e_x - p0_x e_y.
    ux, uy = flat_xy.T.reshape(3, 2, -1).unbind(1)  # (3, BF) each
    ex, ey = ux.roll(-1, 0) - ux, uy.roll(-1, 0) - uy
    length2 = ex * ex + ey * ey
    # a kept face has no zero-length edge, but its square may underflow
    inverse = torch.where(length2 > 0, 1 / length2, torch.zeros_like(length2))
    ax, ay = ex * inverse, ey * inverse
    signed_ex, signed_ey = sign * ex, sign * ey
    cross = ux * (uy + ey) - uy * (ux + ex)  # u x v
    table = torch.cat(
        (ux, uy, ex, ey, ax * step, -(ux * ax + uy * ay), ax, ay, -sign * cross,
         signed_ex, signed_ey * step, signed_ey)
    )  # fmt: skip
    # gather, not index_select along dim 1: the same copy, but gather runs on every thread
    (ux, uy, ex, ey, t1, t0, ax, ay, w0, signed_ex, w1, signed_ey) = (
        table.gather(1, chunks.face.expand(table.shape[0], -1)).view(12, 3, -1).unbind(0)
    )
    x0, y0 = chunks.x0, chunks.y0
    t0 = t0.addcmul_(ax, x0).addcmul_(ay, y0)
    w0 = w0.addcmul_(signed_ex, y0, value=-1).addcmul_(signed_ey, x0)
    return _Edges(ux - x0, uy - y0, ex, ey, t0, t1, w0, w1)


def _nearest_on_edge(edges: _Edges, i: int, j: torch.Tensor, shift: torch.Tensor, out):
    """Into ``out = (t, gx, gy, d2)``, each (chunk, C): the nearest point of edge ``i`` to
    pixel ``j`` of each chunk, at parameter ``t``, its offset ``g`` from the pixel and the
    squared distance ``d2`` (``d2`` may be None: not computed)."""
    t, gx, gy, d2 = out
    torch.addcmul(edges.t0[i], edges.t1[i], j, out=t).clamp_(0, 1)
    torch.sub(edges.rel_x[i], shift, out=gx).addcmul_(t, edges.ex[i])
    torch.addcmul(edges.rel_y[i], t, edges.ey[i], out=gy)
    if d2 is not None:
        torch.mul(gx, gx, out=d2).addcmul_(gy, gy)


class _SoftCoverage(torch.autograd.Function):
    r"""Per pixel, the summed ``softplus(-delta / sigma)`` of the faces within the cutoff
    (``-log`` of the probability that no face covers it), with a hand-written backward.

    ``delta`` is the signed squared distance (negative inside) from each chunk pixel to its
    face, on (chunk, C) tensors with the per-face terms broadcast from (C,): the long
    dimension innermost keeps the loops vectorised; comparisons and selections on long
    tensors cost several times the arithmetic, so the nearest edge is a minimum, the inside
    test a maximum of the edge functions and the sign a ``copysign``; and every (chunk, C)
    temporary is a buffer reused across the three edges, since a fresh allocation of that size
    costs more than the operation that fills it. With the nearest point
    :math:`q = u + t (v - u)` on the nearest edge :math:`(u, v)` and :math:`g = q - p`,
    :math:`d^2 = \|g\|^2` and, since :math:`t` is optimal (or clamped),
    :math:`\partial d^2 / \partial u = 2 (1 - t) g` and
    :math:`\partial d^2 / \partial v = 2 t g`; the backward recomputes the three edges rather
    than keeping them. Differentiable once (the render losses need no more).
    """

    @staticmethod
    def forward(ctx, flat_xy, sign, chunks, step, sigma, radius2, image_rows):
        edges = _edges(flat_xy, sign, chunks, step)
        width = chunks.width
        j = torch.arange(width, dtype=flat_xy.dtype, device=flat_xy.device)[:, None]
        shift = j * step
        t, gx, gy, d2, w, delta, w_max = (
            flat_xy.new_empty(width, chunks.face.numel()) for _ in range(7)
        )
        for i in range(3):
            _nearest_on_edge(edges, i, j, shift, (t, gx, gy, delta if i == 0 else d2))
            torch.addcmul(edges.w0[i], edges.w1[i], j, out=w_max if i == 0 else w)
            if i > 0:
                torch.minimum(delta, d2, out=delta)
                torch.maximum(w_max, w, out=w_max)
        torch.copysign(delta, w_max, out=delta)  # negative inside
        # 1 where the face counts (nearer than the cutoff), else 0
        counted = torch.sub(radius2, delta, out=w).sign_().clamp_(min=0)
        # softplus(z) = log(1 + e^z); beyond z = 80 every silhouette value is 1 in any dtype
        exp_z = torch.mul(delta, -1 / sigma, out=t).clamp_(max=80).exp_()
        terms = torch.log1p(exp_z, out=gx).mul_(counted)
        pixel = chunks.base + j.long()
        log_uncovered = flat_xy.new_zeros(image_rows * chunks.pitch)
        log_uncovered.scatter_add_(0, pixel.reshape(-1), terms.reshape(-1))
        if ctx.needs_input_grad[0]:
            # d term / d delta = -counted sigmoid(z) / sigma, and the gradients 2 (1 - t) g
            # and 2 t g of the squared distance take the sign of delta: their common factor
            slope = exp_z.div_(torch.add(exp_z, 1, out=gy)).mul_(counted)
            slope = torch.copysign(slope, delta, out=slope).mul_(-2 / sigma)
            ctx.save_for_backward(delta, slope, *edges)
            ctx.chunks, ctx.step, ctx.num_faces = chunks, step, flat_xy.shape[0]
        return log_uncovered

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_log_uncovered, *unused):
        delta, slope, *saved = ctx.saved_tensors
        edges, chunks = _Edges(*saved), ctx.chunks
        width = chunks.width
        j = torch.arange(width, dtype=delta.dtype, device=delta.device)[:, None]
        shift = j * ctx.step
        pixel = (chunks.base + j.long()).reshape(-1)
        scaled = grad_log_uncovered.index_select(0, pixel).view_as(delta).mul_(slope)
        d2_min = delta.abs()
        t, gx, gy, d2, nearest, taken, product = (torch.empty_like(delta) for _ in range(7))
        start, end = [], []
        for i in range(3):
            _nearest_on_edge(edges, i, j, shift, (t, gx, gy, d2 if i < 2 else None))
            # 1 where edge i is the nearest; the first of equals takes a tie (two edges
            # meeting at their common corner), and edge 2 takes what the others left
            if i < 2:
                torch.sub(d2, d2_min, out=nearest).sign_().neg_().add_(1)
            if i == 0:
                taken.copy_(nearest)
            elif i == 1:
                nearest.mul_(torch.sub(1, taken, out=product))
                taken.add_(nearest)
            else:
                torch.sub(1, taken, out=nearest)
            h = nearest.mul_(scaled)
            sum_x = torch.mul(h, gx, out=product).sum(0)
            sum_y = torch.mul(h, gy, out=product).sum(0)
            h.mul_(t)
            end_x = torch.mul(h, gx, out=product).sum(0)
            end_y = torch.mul(h, gy, out=product).sum(0)
            start.append((sum_x - end_x, sum_y - end_y))
            end.append((end_x, end_y))
        # corner i starts edge i and ends edge i - 1
        per_chunk = torch.stack(
            [start[i][k] + end[i - 1][k] for i in range(3) for k in range(2)], dim=1
        )
        grad = per_chunk.new_zeros(ctx.num_faces, 6).index_add_(0, chunks.face, per_chunk)
        return grad, None, None, None, None, None, None, None
