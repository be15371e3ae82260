"""Tests for the row chunks behind the soft silhouette (``ttp.render._candidates.row_chunks``).

Reference: the brute-force distance from every pixel centre to every triangle
(``render_reference.point_triangle_signed_sq_distance``, numpy float64). Every pixel within the
margin of a kept face must be covered by exactly one of that face's chunks (no pixel lost, none
counted twice), and every other pixel of a chunk must be farther than the margin, since the
renderer's own distance test is what leaves those out (a chunk's pixels past the image's
right edge land in the buffer's spare columns).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from render_builders import special_faces, triangle_soup
from render_reference import pixel_grid, point_triangle_signed_sq_distance

from ttp.render._candidates import face_corners, renderable_faces, row_candidates, row_chunks


def chunk_pixels(chunks, height, width):
    """Per chunk pixel: (face, pixel of its image, ``row * W + col``, or -1 past the right
    edge)."""
    j = torch.arange(chunks.width)
    slot = chunks.base[:, None] + j  # (C, width) in the (B * H, pitch) buffer
    image_row, col = slot // chunks.pitch, slot % chunks.pitch
    pixel = torch.where(col < width, image_row % height * width + col, -1)
    return chunks.face[:, None].expand_as(pixel), pixel


@pytest.mark.parametrize("margin", [0.0, 0.03, 0.2])
@pytest.mark.parametrize("size", [(9, 7), (23, 40)])
@pytest.mark.parametrize("chunk", [1, 3, 8])
def test_covers_every_near_pixel_once(margin, size, chunk, generator) -> None:
    verts, faces = triangle_soup(2, 7, generator=generator)
    extra, extra_faces = special_faces()
    verts = torch.cat((verts, extra.expand(2, -1, -1)), 1)
    faces = torch.cat((faces, extra_faces + 21))
    height, width = size
    corners = face_corners(verts, faces)
    _, keep = renderable_faces(corners, False)
    chunks = row_chunks(corners, keep, height, width, margin=margin, chunk=chunk)
    face, pixel = chunk_pixels(chunks, height, width)
    # each chunk lies in its own face's image
    image = (chunks.base // chunks.pitch) // height
    assert (image == chunks.face // faces.shape[0]).all()
    num_faces = faces.shape[0]
    px, py = pixel_grid(height, width)
    listed = np.zeros((2 * num_faces, height * width), dtype=np.int64)
    np.add.at(listed, (face[pixel >= 0].numpy(), pixel[pixel >= 0].numpy()), 1)
    for flat in range(2 * num_faces):
        b, f = divmod(flat, num_faces)
        if keep[b, f]:
            delta = point_triangle_signed_sq_distance(corners[b, f].numpy(), px, py)
            near = delta.reshape(-1) <= margin**2
        else:  # degenerate: no chunk
            near = np.zeros(height * width, dtype=bool)
            assert listed[flat].sum() == 0
        assert (listed[flat][near] == 1).all(), (flat, np.flatnonzero(listed[flat][near] != 1))
        assert (listed[flat] <= 1).all()


def test_no_chunks_without_faces() -> None:
    corners = torch.zeros(2, 0, 3, 3)
    chunks = row_chunks(corners, torch.zeros(2, 0, dtype=torch.bool), 5, 6, margin=0.1)
    assert chunks.face.numel() == 0 and chunks.pitch == 6 + chunks.width


@pytest.mark.parametrize("size", [(9, 7), (23, 40)])
def test_row_candidates_hold_every_covered_centre_once(size, generator) -> None:
    """The rasteriser's pairs: every pixel centre inside (or on) a kept face is paired with
    it exactly once, and the pairs are barely more than those (the face's extent per row)."""
    verts, faces = triangle_soup(2, 7, generator=generator)
    extra, extra_faces = special_faces()
    verts = torch.cat((verts, extra.expand(2, -1, -1)), 1)
    faces = torch.cat((faces, extra_faces + 21))
    height, width = size
    corners = face_corners(verts, faces)
    _, keep = renderable_faces(corners, False)
    cand = row_candidates(corners, keep, height, width)
    listed = np.zeros((2 * faces.shape[0], 2 * height * width), dtype=np.int64)
    np.add.at(listed, (cand.face.numpy(), cand.pixel.numpy()), 1)
    assert listed.max() <= 1
    px, py = pixel_grid(height, width)
    covered = 0
    for flat in range(2 * faces.shape[0]):
        b, f = divmod(flat, faces.shape[0])
        if not keep[b, f]:
            assert listed[flat].sum() == 0
            continue
        inside = point_triangle_signed_sq_distance(corners[b, f].numpy(), px, py) <= 0
        image = listed[flat, b * height * width : (b + 1) * height * width]
        assert (image[inside.reshape(-1)] == 1).all(), flat
        covered += int(inside.sum())
    # pixel centres match their flat index
    col, row = cand.pixel % width, cand.pixel // width % height
    torch.testing.assert_close(cand.x, (2 * col.double() + 1) / width - 1, rtol=0, atol=0)
    torch.testing.assert_close(cand.y, (2 * row.double() + 1) / height - 1, rtol=0, atol=0)
    # and at most the two ends of a row beyond them (the slack of the extents)
    rows = torch.unique(cand.face * 2 * height + cand.pixel // width).numel()
    assert covered <= cand.face.numel() <= covered + 2 * rows
