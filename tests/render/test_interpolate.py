"""Tests for ttp.render.interpolate.

Reference: ``A(p, k) = sum_j lambda_j(p, k) a_{F(p, k)_j}`` computed in numpy from the naive
rasteriser's fragments (``render_reference.rasterize_naive``), zero on background; and the
identities that an affine attribute (the vertices' own NDC x, y, z) interpolates to the pixel
centre and to the z-buffer depth.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from render_builders import jittered_grid, special_faces, triangle_soup
from render_reference import pixel_grid, rasterize_naive

from ttp.geometry import ShapeError
from ttp.render import interpolate, rasterize


def test_matches_naive(generator) -> None:
    verts, faces = triangle_soup(2, 12, generator=generator)
    attributes = torch.randn(2, verts.shape[1], 4, generator=generator, dtype=torch.float64)
    fragments = rasterize(verts, faces, (11, 15), 3)
    out = interpolate(fragments, faces, attributes)
    assert out.shape == (2, 11, 15, 3, 4)
    face_index, bary, _ = rasterize_naive(verts, faces, (11, 15), 3)
    a, f = attributes.numpy(), faces.numpy()
    expected = np.zeros(out.shape)
    for b, i, j, k in zip(*np.nonzero(face_index >= 0), strict=True):
        corners = f[face_index[b, i, j, k]]
        expected[b, i, j, k] = bary[b, i, j, k] @ a[b, corners]
    np.testing.assert_allclose(out.numpy(), expected, rtol=0, atol=1e-12)
    assert (out[fragments.face_index < 0] == 0).all()


def test_affine_attributes_reproduce_position_and_depth(generator) -> None:
    """Interpolating the vertices' own x, y gives the pixel centre, z gives the depth."""
    verts, faces = jittered_grid(5, 5, generator=generator)
    fragments = rasterize(verts, faces, (12, 17), 2)
    out = interpolate(fragments, faces, verts)
    fg = fragments.face_index >= 0
    px, py = pixel_grid(12, 17)
    centres = torch.as_tensor(np.stack((px, py), -1))[None, :, :, None].expand(1, 12, 17, 2, 2)
    torch.testing.assert_close(out[..., :2][fg], centres[fg], rtol=0, atol=1e-12)
    torch.testing.assert_close(out[..., 2][fg], fragments.depth[fg], rtol=0, atol=1e-12)


def test_shared_attributes_broadcast(generator) -> None:
    """(N, C) attributes act like the same (B, N, C) attributes for every batch element."""
    verts, faces = triangle_soup(3, 6, generator=generator)
    colours = torch.rand(verts.shape[1], 3, generator=generator, dtype=torch.float64)
    fragments = rasterize(verts, faces, 10, 2)
    shared = interpolate(fragments, faces, colours)
    batched = interpolate(fragments, faces, colours.expand(3, -1, -1))
    assert torch.equal(shared, batched)


def test_batched_equals_looped(generator) -> None:
    verts, faces = triangle_soup(3, 6, generator=generator)
    attributes = torch.randn(3, verts.shape[1], 2, generator=generator, dtype=torch.float64)
    fragments = rasterize(verts, faces, 10, 2)
    batched = interpolate(fragments, faces, attributes)
    for b in range(3):
        single = interpolate(
            rasterize(verts[b : b + 1], faces, 10, 2), faces, attributes[b : b + 1]
        )
        assert torch.equal(batched[b], single[0])


def test_dtype_and_device(dtype, tol, device, generator) -> None:
    verts, faces = triangle_soup(2, 6, generator=generator)
    attributes = torch.rand(2, verts.shape[1], 3, generator=generator, dtype=torch.float64)
    fragments = rasterize(verts.to(device, dtype), faces.to(device), 12)
    out = interpolate(fragments, faces.to(device), attributes.to(device, dtype))
    assert out.dtype == dtype and out.device == device
    reference = interpolate(rasterize(verts, faces, 12), faces, attributes)
    same = (fragments.face_index.cpu() == rasterize(verts, faces, 12).face_index)[..., 0]
    torch.testing.assert_close(out.cpu().double()[same], reference[same], **tol)


def test_gradcheck_attributes_and_vertices(generator) -> None:
    """d/d attributes (linear) and d/d vertices through the barycentrics, K = 2."""
    verts, faces = jittered_grid(3, 3, generator=generator)
    more, more_faces = triangle_soup(1, 2, generator=generator, spread=0.8)
    verts, faces = torch.cat((verts, more), 1), torch.cat((faces, more_faces + 9))
    attributes = torch.randn(1, verts.shape[1], 2, generator=generator, dtype=torch.float64)
    covered = rasterize(verts, faces, 16, 2).face_index >= 0
    assert covered[..., 1].sum() > 10

    def fn(v, a):
        fragments = rasterize(v, faces, 16, 2)
        assert torch.equal(fragments.face_index >= 0, covered)
        return interpolate(fragments, faces, a)

    inputs = (verts.clone().requires_grad_(), attributes.clone().requires_grad_())
    torch.autograd.gradcheck(fn, inputs, fast_mode=True)


def test_gradcheck_shared_attributes(generator) -> None:
    verts, faces = triangle_soup(2, 3, generator=generator)
    fragments = rasterize(verts, faces, 12)
    colours = torch.rand(verts.shape[1], 3, generator=generator, dtype=torch.float64)
    torch.autograd.gradcheck(
        lambda a: interpolate(fragments, faces, a), (colours.requires_grad_(),), fast_mode=True
    )


def test_degenerate_faces_finite_gradients(generator) -> None:
    verts, faces = triangle_soup(1, 6, generator=generator)
    extra, extra_faces = special_faces()
    verts = torch.cat((verts, extra[None]), 1).requires_grad_()
    faces = torch.cat((faces, extra_faces + 18))
    attributes = torch.rand(1, verts.shape[1], 3, dtype=torch.float64, requires_grad=True)
    out = interpolate(rasterize(verts, faces, 16, 3), faces, attributes)
    assert torch.isfinite(out).all()
    out.sum().backward()
    assert torch.isfinite(verts.grad).all() and torch.isfinite(attributes.grad).all()


def test_non_finite_attributes_off_screen_stay_out() -> None:
    """A NaN attribute on a vertex that covers no pixel does not leak into the image."""
    verts = torch.tensor(
        [[[-0.9, -0.9, 0.0], [0.9, -0.9, 0.0], [-0.9, 0.9, 0.0], [3.0, 3.0, 0.0]]],
        dtype=torch.float64,
    )
    faces = torch.tensor([[0, 1, 2]])
    attributes = torch.tensor([[[1.0], [2.0], [3.0], [float("nan")]]], dtype=torch.float64)
    out = interpolate(rasterize(verts, faces, 8), faces, attributes)
    assert torch.isfinite(out).all()


def test_errors(generator) -> None:
    verts, faces = triangle_soup(2, 2, generator=generator)
    fragments = rasterize(verts, faces, 8)
    attributes = torch.rand(2, 6, 3, dtype=torch.float64)
    with pytest.raises(TypeError, match="fragments"):
        interpolate((fragments.face_index, fragments.barycentric), faces, attributes)
    with pytest.raises(ShapeError, match="attributes"):
        interpolate(fragments, faces, attributes[:1])  # batch 1, fragments batch 2
    with pytest.raises(ShapeError, match="attributes"):
        interpolate(fragments, faces, attributes[0, :, 0])  # (N,): missing channels
    with pytest.raises(ShapeError, match="attributes"):
        interpolate(fragments, faces, attributes[None])
    with pytest.raises(TypeError, match="attributes"):
        interpolate(fragments, faces, attributes.long())
    with pytest.raises(TypeError, match="attributes"):
        interpolate(fragments, faces, attributes.numpy())
    with pytest.raises(ValueError, match="faces"):
        interpolate(fragments, faces, attributes[:, :4])  # faces index vertex 5
    with pytest.raises(TypeError, match="faces"):
        interpolate(fragments, faces.double(), attributes)
    with pytest.raises(ShapeError, match="faces"):
        interpolate(fragments, faces.T, attributes)
