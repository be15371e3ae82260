"""What every render entry shares: argument checks, the pixel grid, and (face, pixel) candidates.

The fast path never forms the dense ``H x W x F`` product: each face lists only the pixels near
it, all faces at once with ``repeat_interleave``, so there is no Python loop over faces or
pixels and the work grows with the pixels the mesh covers, not with the image size times the
face count.

- :func:`bbox_candidates`: the pixels whose centres (or squares) fall in the face's bounding
  box, grown by a margin: the limit of tile binning with one-pixel tiles (the visibility
  test's pairs).
- :func:`row_candidates`: per image row, the centres within the face's x extent on that row
  (from the triangle's horizontal slice in closed form): barely more pairs than covered pixels
  (the rasteriser's).
- :func:`row_chunks`: the same runs, grown by a margin, cut into chunks of a fixed width, for
  kernels whose per-pixel terms are affine along a row (the soft silhouette's): each chunk is
  one column of ``(chunk, C)`` tensors, so the per-face terms broadcast instead of being
  gathered per pixel.
"""

from __future__ import annotations

import numbers
from typing import NamedTuple

import torch

from ttp.geometry.validation import ShapeError, check_faces, check_tensor, check_values


def image_hw(image_size: object) -> tuple[int, int]:
    """``image_size`` as ``(H, W)``: an int for square images or a pair of positive ints
    (Python or numpy integers)."""
    if isinstance(image_size, bool):
        raise TypeError(f"image_size: expected an int or (H, W), got {image_size!r}")
    if isinstance(image_size, numbers.Integral):  # Python and numpy integers
        hw = (int(image_size), int(image_size))
    elif (
        isinstance(image_size, (tuple, list, torch.Size))
        and len(image_size) == 2
        and all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in image_size)
    ):
        hw = (int(image_size[0]), int(image_size[1]))
    else:
        raise TypeError(f"image_size: expected an int or a pair (H, W) of ints, got {image_size!r}")
    if min(hw) < 1:
        raise ValueError(f"image_size: expected positive sizes, got {hw}")
    return hw


def check_mesh_batch(verts: object, faces: object, *, check: bool = True) -> None:
    """``verts (B, N, 3)`` floating, ``faces (F, 3)`` integer indices into ``N``, same device;
    with ``check`` also finite vertices."""
    if isinstance(verts, torch.Tensor) and verts.ndim == 2:
        raise ShapeError(
            f"verts: expected shape (B, N, 3), got {tuple(verts.shape)}: "
            "add the batch dimension of one mesh with verts[None]"
        )
    check_tensor(verts, "verts", ("B", "N", 3))
    check_faces(faces, verts.shape[1])
    if faces.device != verts.device:
        raise TypeError(f"faces: expected device {verts.device} like verts, got {faces.device}")
    if check:
        check_values(verts, "verts")


def pixel_centres(length: int, like: torch.Tensor) -> torch.Tensor:
    """``(length,)`` NDC pixel centres ``(2 j + 1) / length - 1`` (``align_corners=False``)."""
    idx = torch.arange(length, device=like.device, dtype=like.dtype)
    return (2 * idx + 1) / length - 1


def cross2(ax: torch.Tensor, ay: torch.Tensor, bx: torch.Tensor, by: torch.Tensor) -> torch.Tensor:
    """z component of the 2D cross product ``a x b``."""
    return ax * by - ay * bx


def face_corners(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``(B, F, 3, 3)`` corner coordinates ``[b, f, corner, xyz]``."""
    batch, num_verts = verts.shape[:2]
    # one 1-D gather of the flattened batch: its backward is an index_add, where
    # ``verts[:, faces]`` takes an accumulating index_put (1.5x the time, forward + backward)
    flat = faces.reshape(1, -1) + num_verts * torch.arange(batch, device=faces.device)[:, None]
    gathered = verts.reshape(batch * num_verts, 3).index_select(0, flat.reshape(-1))
    return gathered.view(batch, faces.shape[0], 3, 3)


def signed_area2(corners: torch.Tensor) -> torch.Tensor:
    """``(B, F)`` twice the signed screen-space area; negative for faces that face the camera.

    With x right, y down and the camera looking along +z, a face whose outward normal points
    at the camera (towards -z) has ``(b - a) x (c - a)`` with a negative z component.
    """
    a, b, c = corners[..., 0, :2], corners[..., 1, :2], corners[..., 2, :2]
    return cross2(
        b[..., 0] - a[..., 0], b[..., 1] - a[..., 1], c[..., 0] - a[..., 0], c[..., 1] - a[..., 1]
    )


class Candidates(NamedTuple):
    """(face, pixel) pairs whose pixel centre lies in the face's grown bounding box.

    ``face`` indexes the flattened ``B * F`` faces, ``pixel`` the flattened ``B * H * W``
    pixels; ``x``, ``y`` are that pixel centre's NDC coordinates.
    """

    face: torch.Tensor
    pixel: torch.Tensor
    x: torch.Tensor
    y: torch.Tensor


def _pixel_range(
    lo: torch.Tensor, hi: torch.Tensor, length: int, squares: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """First and last pixel index whose centre (or, with ``squares``, whose square) meets
    ``[lo, hi]`` (NDC), clamped to the image."""
    if squares:
        # square j spans [2j / length - 1, 2(j + 1) / length - 1]
        first = torch.floor((lo + 1) * length / 2).clamp(0, length)
        last = torch.floor((hi + 1) * length / 2).clamp(-1, length - 1)
    else:
        # centre j is at (2j + 1) / length - 1, so j = ((x + 1) length - 1) / 2
        first = torch.ceil(((lo + 1) * length - 1) / 2).clamp(0, length)
        last = torch.floor(((hi + 1) * length - 1) / 2).clamp(-1, length - 1)
    return first.long(), last.long()


def bbox_candidates(
    corners: torch.Tensor,
    keep: torch.Tensor,
    height: int,
    width: int,
    margin: float = 0.0,
    squares: bool = False,
) -> Candidates:
    """Every (face, pixel) pair with the pixel centre inside the face's bounding box +- margin
    (with ``squares``: every pixel whose square meets the box).

    Args:
        corners: (B, F, 3, 3) face corners (read without gradients).
        keep: (B, F) bool, the faces to consider (finite, not culled, not degenerate).
        height, width: image size.
        margin: NDC distance by which each bounding box grows on every side.
        squares: pair a face with the pixels whose squares, not centres, its box meets.
    """
    with torch.no_grad():
        batch, num_faces = corners.shape[:2]
        xy = corners[..., :2].detach()
        lo = xy.amin(dim=2) - margin  # (B, F, 2)
        hi = xy.amax(dim=2) + margin
        x0, x1 = _pixel_range(lo[..., 0], hi[..., 0], width, squares)
        y0, y1 = _pixel_range(lo[..., 1], hi[..., 1], height, squares)
        nx = (x1 - x0 + 1).clamp(min=0)
        ny = (y1 - y0 + 1).clamp(min=0)
        count = torch.where(keep, nx * ny, torch.zeros_like(nx)).reshape(-1)
        total = int(count.sum())
        device = xy.device
        face = torch.repeat_interleave(
            torch.arange(batch * num_faces, device=device), count, output_size=total
        )
        # per face, gathered per pair (one 1-D gather each: index_select of a 2-D int64 table
        # is several times slower): the first pair's index, the box's width, its corner and
        # that corner's flat pixel
        corner_pixel = (torch.arange(batch, device=device)[:, None] * height + y0) * width + x0
        start, row_len, col, row, pixel = (
            t.reshape(-1).index_select(0, face)
            for t in (torch.cumsum(count, 0) - count, nx, x0, y0, corner_pixel)
        )
        offset = torch.arange(total, device=device).sub_(start)
        down = offset // row_len
        across = offset.sub_(down * row_len)
        pixel = pixel.add_(down * width).add_(across)
        # the centres as pixel_centres computes them (bit for bit: edge ties are exact)
        x = pixel_centres(width, xy).index_select(0, col.add_(across))
        y = pixel_centres(height, xy).index_select(0, row.add_(down))
    return Candidates(face, pixel, x, y)


def edge_functions(
    corners_xy: torch.Tensor, x: torch.Tensor, y: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Unnormalised barycentrics of points ``(x, y)`` in the triangles ``corners_xy (M, 3, 2)``.

    ``w0 = (b - p) x (c - p)``, ``w1 = (c - p) x (a - p)``, ``w2 = (a - p) x (b - p)``; they sum
    to twice the signed area, and all share its sign exactly when the point is inside.
    """
    ax, ay = corners_xy[:, 0, 0] - x, corners_xy[:, 0, 1] - y
    bx, by = corners_xy[:, 1, 0] - x, corners_xy[:, 1, 1] - y
    cx, cy = corners_xy[:, 2, 0] - x, corners_xy[:, 2, 1] - y
    return cross2(bx, by, cx, cy), cross2(cx, cy, ax, ay), cross2(ax, ay, bx, by)


def renderable_faces(
    corners: torch.Tensor, cull_backfaces: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(area2, keep)``: twice the signed area (B, F) and the faces worth rasterising.

    Faces with a non-finite corner or zero area (edge-on or collapsed) are dropped; with
    ``cull_backfaces`` so are faces whose outward side points away from the camera.
    """
    area2 = signed_area2(corners)
    with torch.no_grad():
        # a sum is non-finite where any term is (a reduction of bools over the 9 coordinates
        # took 4x as long); finite coordinates whose sum overflows lie far outside any image
        keep = torch.isfinite(corners.flatten(2).sum(2)) & (area2 != 0)
        if cull_backfaces:
            keep &= area2 < 0
    return area2, keep


class RowChunks(NamedTuple):
    """Runs of ``width`` consecutive pixels of one image row, covering the pixels near a face.

    Chunk ``c`` covers the pixels ``col + j``, ``j < width``, of one row: ``face`` indexes the
    flattened ``B * F`` faces, and ``base`` is the pixel ``j = 0`` in a ``(B * H, pitch)``
    buffer, ``pitch = W + width``, whose last ``width`` columns catch the pixels that lie
    past the image's right edge; ``x0``, ``y0`` are the NDC coordinates of pixel ``j = 0``
    (a pixel step is ``2 / W`` in x). The pixels of a chunk beyond the face's run are farther
    from the face than the margin, so a renderer's own distance test leaves them out.
    """

    face: torch.Tensor
    base: torch.Tensor
    x0: torch.Tensor
    y0: torch.Tensor
    width: int
    pitch: int


def _slice_terms(xy: torch.Tensor) -> torch.Tensor:
    """``(8, F)``, per triangle ``xy (F, 3, 2)`` with its corners sorted by y into top, middle
    and bottom: ``x_top, y_top, x_mid, y_mid, y_bottom`` and the slopes ``dx / dy`` of the
    long edge (top to bottom) and of the two short ones (top to middle, middle to bottom;
    0 for a horizontal one). The triangle's horizontal slice at height ``y`` then runs from
    the long edge, ``x_top + s (y - y_top)``, to the short ones,
    ``x_mid + s1 min(y - y_mid, 0) + s2 max(y - y_mid, 0)``."""
    order = xy[..., 1].argsort(dim=1)
    top, mid, bottom = xy.gather(1, order[..., None].expand(-1, -1, 2)).unbind(1)
    (xt, yt), (xm, ym), (xb, yb) = top.unbind(-1), mid.unbind(-1), bottom.unbind(-1)

    def slope(x0, y0, x1, y1):
        dy = y1 - y0
        return torch.where(dy > 0, (x1 - x0) / torch.where(dy > 0, dy, 1), 0)

    return torch.stack(
        (xt, yt, xm, ym, yb, slope(xt, yt, xb, yb), slope(xt, yt, xm, ym), slope(xm, ym, xb, yb))
    )


def _band_extent(
    terms: torch.Tensor, y: torch.Tensor, margin: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """x extent of the triangles with slice terms ``terms (8, R)`` (:func:`_slice_terms`)
    within the bands ``[y - margin, y + margin]``: the extremes of their slices at the band's
    ends (clamped to the triangle) and at the middle corner's height clamped into the band
    (between them each side of the slice is linear)."""
    xt, yt, xm, ym, yb, s_long, s1, s2 = terms
    lo = torch.clamp(y - margin, yt, yb)
    hi = torch.clamp(y + margin, yt, yb)
    mid = torch.clamp(ym, lo, hi)
    xs = []
    for h in (lo, hi):
        xs.append(torch.addcmul(xt, s_long, h - yt))
    for h in (lo, hi, mid):
        offset = h - ym
        xs.append(torch.addcmul(xm, s2, offset.clamp(min=0)).addcmul_(s1, offset.clamp_(max=0)))
    xs = torch.stack(xs)
    return xs.amin(0), xs.amax(0)


def _face_rows(
    corners: torch.Tensor, keep: torch.Tensor, height: int, width: int, margin: float
) -> tuple[torch.Tensor, ...]:
    """Per image row near each kept face, in face order: ``(face, row, x_lo, x_hi)``, the face
    (flattened ``B * F``), the row and the first and last column of the pixel centres within
    ``margin`` of the face in that row (the face's x extent within ``margin`` of the row, a
    superset of those pixels by a sliver of slack; ``x_lo > x_hi`` for none)."""
    batch, num_faces = corners.shape[:2]
    device = corners.device
    xy = corners[..., :2].detach().reshape(batch * num_faces, 6).contiguous().view(-1, 3, 2)
    # rounding in the extents must never drop a pixel at the margin: a slack of a few units
    # in the last place of the largest coordinate
    kept = keep.reshape(-1)
    largest = float(torch.where(kept[:, None, None], xy.abs(), 0).amax()) if kept.any() else 0
    grow = margin + 16 * torch.finfo(xy.dtype).eps * (1 + margin + largest)
    y_lo, y_hi = _pixel_range(xy[..., 1].amin(1) - grow, xy[..., 1].amax(1) + grow, height)
    num_rows = torch.where(kept, (y_hi - y_lo + 1).clamp(min=0), 0)
    face = torch.repeat_interleave(torch.arange(batch * num_faces, device=device), num_rows)
    first_row = (torch.cumsum(num_rows, 0) - num_rows - y_lo).index_select(0, face)
    row = torch.arange(face.numel(), device=device) - first_row
    y = (2 * row.to(xy.dtype) + 1) / height - 1
    xmin, xmax = _band_extent(_slice_terms(xy).index_select(1, face), y, grow)
    x_lo, x_hi = _pixel_range(xmin - grow, xmax + grow, width)
    return face, row, x_lo, x_hi


def row_candidates(
    corners: torch.Tensor, keep: torch.Tensor, height: int, width: int
) -> Candidates:
    """Every (face, pixel) pair with the pixel centre in the face's x extent on the pixel's row
    (a superset of the centres inside the face: about half the pairs of
    :func:`bbox_candidates` for a triangle), in face order.

    Args:
        corners: (B, F, 3, 3) face corners (read without gradients).
        keep: (B, F) bool, the faces to consider.
        height, width: image size.
    """
    with torch.no_grad():
        num_faces = corners.shape[1]
        device = corners.device
        face, row, x_lo, x_hi = _face_rows(corners, keep, height, width, 0.0)
        run = (x_hi - x_lo + 1).clamp(min=0)
        total = int(run.sum())
        row_of = torch.repeat_interleave(
            torch.arange(face.numel(), device=device), run, output_size=total
        )
        # per row, gathered per pair (1-D gathers): its face, its image row and the column of
        # its first pair as if the pair's index were its offset
        image_row = face // num_faces * height + row
        face, image_row, col = (
            t.index_select(0, row_of)
            for t in (face, image_row, x_lo - (torch.cumsum(run, 0) - run))
        )
        col = col.add_(torch.arange(total, device=device))
        pixel = image_row * width + col
        # the centres as pixel_centres computes them (bit for bit: edge ties are exact)
        x = pixel_centres(width, corners).index_select(0, col)
        y = pixel_centres(height, corners).index_select(0, image_row % height)
    return Candidates(face, pixel, x, y)


def row_chunks(
    corners: torch.Tensor,
    keep: torch.Tensor,
    height: int,
    width: int,
    margin: float = 0.0,
    chunk: int = 8,
) -> RowChunks:
    """The pixels whose centres lie within ``margin`` of each kept face, as row chunks.

    Each face's rows are those of its bounding box grown by ``margin``; in each row the run
    is the face's x extent within ``margin`` of the row (a superset of the pixels within
    ``margin`` of the face, tighter than the box), cut into chunks of ``chunk`` pixels. A
    renderer evaluates all chunks as ``(chunk, C)`` tensors whose per-face terms broadcast
    from ``(C,)``: no per-pixel gather, and the long dimension innermost.

    Args:
        corners: (B, F, 3, 3) face corners (read without gradients).
        keep: (B, F) bool, the faces to consider.
        height, width: image size.
        margin: NDC distance.
        chunk: pixels per chunk.
    """
    with torch.no_grad():
        num_faces = corners.shape[1]
        device = corners.device
        face, row, x_lo, x_hi = _face_rows(corners, keep, height, width, margin)
        num_chunks = (x_hi - x_lo + chunk).clamp(min=0) // chunk
        row_of = torch.repeat_interleave(torch.arange(face.numel(), device=device), num_chunks)
        first_chunk = torch.cumsum(num_chunks, 0) - num_chunks
        # per row: its face, row, and its first chunk's first column as if it were chunk 0
        face, row, col = (
            t.index_select(0, row_of) for t in (face, row, x_lo - chunk * first_chunk)
        )
        col = col + chunk * torch.arange(row_of.numel(), device=device)
        pitch = width + chunk
        base = ((face // num_faces) * height + row) * pitch + col
        x0 = (2 * col.to(corners.dtype) + 1) / width - 1
        y0 = (2 * row.to(corners.dtype) + 1) / height - 1
    return RowChunks(face, base, x0, y0, chunk, pitch)
