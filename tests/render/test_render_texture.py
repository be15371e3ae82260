"""Tests for WeakPerspectiveCamera.transform_points (the rasteriser's input), render_texture,
render_mirrored_texture and TexturedRender.

References:

- ``transform_points`` against ``WeakPerspectiveCamera.project`` / ``depth``.
- ``render_texture`` with texture coordinates an affine map ``A p + b`` of the vertices' own
  NDC positions interpolates to ``A p + b`` at each covered pixel centre ``p``, so the render
  equals ``grid_sample(image, A p + b)`` under the mask (``F.affine_grid`` builds the same
  sampling grid independently); with ``A = I, b = 0`` and the render at the image's size it
  reproduces the image itself.
- ``render_mirrored_texture``: with ``P = diag(-1, 1, 1)``, ``camera.mirror()`` projects ``X``
  to the x-flip of ``camera``'s projection of ``P X`` (WeakPerspectiveCamera.mirror), so its
  render of ``(X, faces)`` is the horizontally flipped render of ``(P X, faces)`` under
  ``camera``, whose winding is reversed (``faces[:, [0, 2, 1]]`` for culling). For a mesh that
  is mirror-symmetric under the vertex permutation ``sigma`` (``X[sigma] = P X``) that is the
  flipped render of ``X`` itself with faces ``sigma(faces)`` and texture points
  ``points2d[sigma]``.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from render_builders import (
    fitting_cameras,
    jittered_grid,
    mirror_permutation,
    sphere,
    symmetrize,
    triangle_soup,
)

from ttp.geometry import ShapeError, WeakPerspectiveCamera
from ttp.render import (
    TexturedRender,
    rasterize,
    render_mirrored_texture,
    render_texture,
)

FLIP = (-1.0, 1.0, 1.0)


def test_transform_points_is_projection_and_depth(dtype, tol, device, generator) -> None:
    verts = torch.randn(2, 7, 3, generator=generator, dtype=torch.float64)
    camera = fitting_cameras(verts[0], 2, generator=generator)
    camera = WeakPerspectiveCamera(
        camera.rotation, torch.randn(2, 2, generator=generator, dtype=torch.float64), camera.scale
    ).to(device, dtype)
    out = camera.transform_points(verts.to(device, dtype))
    assert out.shape == (2, 7, 3) and out.dtype == dtype and out.device == device
    v = verts.to(device, dtype)
    torch.testing.assert_close(out[..., :2], camera.project(v), **tol)
    torch.testing.assert_close(out[..., 2], camera.depth(v), **tol)
    # the formula of docs/conventions.rst: u = s (R X)_xy + t, depth = s (R X)_z
    rotated = v @ camera.rotation.transpose(-1, -2)
    expected = camera.scale[:, None, None] * rotated
    expected[..., :2] += camera.translation[:, None]
    torch.testing.assert_close(out, expected, **tol)


# ---------------------------------------------------------------------------------------------
# render_texture


def test_identity_texture_reproduces_image(generator) -> None:
    """Texture coordinates = the vertices' own positions: the render is the image inside the
    mask (bilinear sampling at a pixel centre returns that pixel) and zero outside."""
    verts, faces = jittered_grid(4, 5, generator=generator)
    verts = torch.cat((verts, verts)) * verts.new_tensor([0.9, 1.1, 1.0])
    image = torch.rand(2, 3, 14, 18, generator=generator, dtype=torch.float64)
    out = render_texture(verts, faces, image, verts[..., :2])
    assert isinstance(out, TexturedRender)
    assert out.image.shape == (2, 3, 14, 18) and out.mask.shape == (2, 14, 18)
    fg = rasterize(verts, faces, (14, 18)).foreground
    assert torch.equal(out.mask, fg.double())
    assert 0 < out.mask.mean() < 1
    torch.testing.assert_close(out.image, image * out.mask[:, None], rtol=0, atol=1e-12)
    assert (out.image[~fg[:, None].expand_as(out.image)] == 0).all()


@pytest.mark.parametrize("render_size", [None, 20, (9, 13)])
def test_affine_texture_is_a_warp(render_size, generator) -> None:
    """Texture coordinates ``A p + b``: the render is ``grid_sample`` of the image on the
    affine grid, inside the mask."""
    verts, faces = triangle_soup(2, 8, generator=generator)
    image = torch.rand(2, 2, 16, 12, generator=generator, dtype=torch.float64)
    theta = torch.tensor(
        [[[0.7, 0.2, 0.1], [-0.1, 0.8, -0.2]], [[-0.9, 0.0, 0.05], [0.3, 0.6, 0.0]]],
        dtype=torch.float64,
    )  # (B, 2, 3): u = A p + b
    points2d = verts[..., :2] @ theta[..., :2].transpose(1, 2) + theta[:, None, :, 2]
    out = render_texture(verts, faces, image, points2d, render_size)
    height, width = (
        (16, 12)
        if render_size is None
        else ((render_size, render_size) if isinstance(render_size, int) else render_size)
    )
    grid = F.affine_grid(theta, (2, 2, height, width), align_corners=False)
    expected = F.grid_sample(image, grid, align_corners=False) * out.mask[:, None]
    torch.testing.assert_close(out.image, expected, rtol=0, atol=1e-12)
    assert out.mask.shape == (2, height, width)


def test_fragments_and_culling_arguments(generator) -> None:
    verts, faces = triangle_soup(1, 10, generator=generator)
    image = torch.rand(1, 3, 12, 12, generator=generator, dtype=torch.float64)
    points2d = torch.rand(1, 30, 2, generator=generator, dtype=torch.float64) * 2 - 1
    fragments = rasterize(verts, faces, 12, cull_backfaces=True)
    given = render_texture(verts, faces, image, points2d, fragments=fragments)
    culled = render_texture(verts, faces, image, points2d, cull_backfaces=True)
    both = render_texture(verts, faces, image, points2d)
    assert torch.equal(given.image, culled.image) and torch.equal(given.mask, culled.mask)
    assert culled.mask.sum() < both.mask.sum()
    # K > 1 fragments: the nearest layer is the one rendered
    layered = render_texture(
        verts, faces, image, points2d, fragments=rasterize(verts, faces, 12, 3)
    )
    torch.testing.assert_close(layered.image, both.image, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="fragments"):
        render_texture(verts, faces, image, points2d, 10, fragments=fragments)


def test_batched_equals_looped(generator) -> None:
    verts, faces = triangle_soup(3, 6, generator=generator)
    image = torch.rand(3, 3, 10, 10, generator=generator, dtype=torch.float64)
    points2d = torch.rand(3, 18, 2, generator=generator, dtype=torch.float64) * 2 - 1
    out = render_texture(verts, faces, image, points2d)
    for b in range(3):
        single = render_texture(verts[b : b + 1], faces, image[b : b + 1], points2d[b : b + 1])
        assert torch.equal(out.image[b], single.image[0])
        assert torch.equal(out.mask[b], single.mask[0])


def test_dtype_and_device(dtype, device, generator) -> None:
    verts, faces = triangle_soup(2, 6, generator=generator)
    image = torch.rand(2, 3, 10, 10, generator=generator, dtype=torch.float64)
    points2d = torch.rand(2, 18, 2, generator=generator, dtype=torch.float64) * 2 - 1
    out = render_texture(
        verts.to(device, dtype),
        faces.to(device),
        image.to(device, dtype),
        points2d.to(device, dtype),
    )
    for t in out:
        assert t.dtype == dtype and t.device == device


def test_gradcheck_points_and_image(generator) -> None:
    verts, faces = jittered_grid(3, 3, generator=generator)
    image = torch.rand(1, 2, 6, 7, generator=generator, dtype=torch.float64)
    points2d = torch.rand(1, 9, 2, generator=generator, dtype=torch.float64) * 1.6 - 0.8
    fragments = rasterize(verts, faces, 10)

    def fn(p, img):
        return render_texture(verts, faces, img, p, 10, fragments=fragments).image

    inputs = (points2d.requires_grad_(), image.requires_grad_())
    torch.autograd.gradcheck(fn, inputs, fast_mode=True)


def test_gradients_reach_vertices(generator) -> None:
    """Through the barycentrics, the vertices get a gradient too (gradcheck, fixed coverage)."""
    verts, faces = jittered_grid(3, 3, generator=generator)
    image = torch.rand(1, 2, 6, 7, generator=generator, dtype=torch.float64)
    points2d = torch.rand(1, 9, 2, generator=generator, dtype=torch.float64) * 1.6 - 0.8
    covered = rasterize(verts, faces, 10).face_index

    def fn(v):
        assert torch.equal(rasterize(v, faces, 10).face_index, covered)
        return render_texture(v, faces, image, points2d, 10).image

    v = verts.clone().requires_grad_()
    torch.autograd.gradcheck(fn, (v,), fast_mode=True)
    fn(v).sum().backward()
    assert v.grad[..., :2].abs().sum() > 0


def test_degenerate_faces_finite(generator) -> None:
    verts, faces = triangle_soup(1, 6, generator=generator)
    verts = torch.cat((verts, verts[:, :3] * verts.new_tensor([1.0, 0.0, 1.0])), 1)  # edge-on
    faces = torch.cat((faces, torch.tensor([[18, 19, 20]])))
    verts.requires_grad_()
    image = torch.rand(1, 3, 12, 12, generator=generator, dtype=torch.float64, requires_grad=True)
    points2d = torch.rand(1, 21, 2, generator=generator, dtype=torch.float64).requires_grad_()
    out = render_texture(verts, faces, image, points2d * 4 - 2)  # some samples outside
    assert torch.isfinite(out.image).all()
    out.image.sum().backward()
    for t in (verts, image, points2d):
        assert torch.isfinite(t.grad).all()


def test_errors(generator) -> None:
    verts, faces = triangle_soup(2, 2, generator=generator)
    image = torch.rand(2, 3, 8, 8, dtype=torch.float64)
    points2d = torch.rand(2, 6, 2, dtype=torch.float64)
    with pytest.raises(ShapeError, match="image"):
        render_texture(verts, faces, image[0], points2d)
    with pytest.raises(ShapeError, match="image"):
        render_texture(verts, faces, image[:1], points2d)
    with pytest.raises(TypeError, match="image"):
        render_texture(verts, faces, (image * 255).to(torch.uint8), points2d)
    with pytest.raises(ShapeError, match="points2d"):
        render_texture(verts, faces, image, points2d[:, :5])
    with pytest.raises(ShapeError, match="points2d"):
        render_texture(verts, faces, image, torch.rand(2, 6, 3, dtype=torch.float64))
    with pytest.raises(ShapeError, match="verts"):
        render_texture(verts[0], faces, image, points2d)
    with pytest.raises(ValueError, match="faces"):
        render_texture(verts, faces + 1, image, points2d)
    with pytest.raises(ValueError, match="image_size"):
        render_texture(verts, faces, image, points2d, 0)
    with pytest.raises(TypeError, match="camera"):
        render_mirrored_texture(torch.eye(3)[None], verts, faces, image, points2d)


# ---------------------------------------------------------------------------------------------
# render_mirrored_texture


def mirror_setup(generator: torch.Generator, batch: int = 2):
    verts, faces = sphere(1)
    perm = mirror_permutation(verts)
    verts = symmetrize(verts * verts.new_tensor([1.0, 0.8, 0.6]), perm)  # an ellipsoid
    flip = verts.new_tensor(FLIP)
    assert torch.equal(verts[perm], verts * flip)
    camera = fitting_cameras(verts, batch, generator=generator, fill=0.8)
    camera = WeakPerspectiveCamera(
        camera.rotation, 0.1 * torch.randn(batch, 2, generator=generator, dtype=verts.dtype),
        camera.scale,
    )  # fmt: skip
    x = verts.expand(batch, -1, -1)
    image = torch.rand(batch, 3, 24, 20, generator=generator, dtype=verts.dtype)
    points2d = torch.rand(batch, len(verts), 2, generator=generator, dtype=verts.dtype) * 2 - 1
    return camera, x, faces, perm, image, points2d


@pytest.mark.parametrize("cull", [False, True], ids=["both_sides", "cull"])
def test_mirrored_is_flipped_render_of_mirrored_mesh(cull, generator) -> None:
    """Any mesh: rendered from ``camera.mirror()`` it is the x-flip of ``P X`` (winding
    reversed) rendered from ``camera``. A triangle soup is not symmetric at all."""
    verts, faces = triangle_soup(2, 10, generator=generator, spread=0.8)
    camera = fitting_cameras(verts[0], 2, generator=generator, fill=0.9)
    image = torch.rand(2, 3, 16, 20, generator=generator, dtype=torch.float64)
    points2d = torch.rand(2, 30, 2, generator=generator, dtype=torch.float64) * 2 - 1
    out = render_mirrored_texture(camera, verts, faces, image, points2d, cull_backfaces=cull)
    mirrored_verts = verts * verts.new_tensor(FLIP)
    ref = render_texture(
        camera.transform_points(mirrored_verts), faces[:, [0, 2, 1]], image, points2d,
        cull_backfaces=cull,
    )  # fmt: skip
    assert 0 < out.mask.mean() < 1
    assert torch.equal(out.mask, ref.mask.flip(-1))
    torch.testing.assert_close(out.image, ref.image.flip(-1), rtol=0, atol=1e-12)


@pytest.mark.parametrize("cull", [False, True], ids=["both_sides", "cull"])
def test_mirrored_symmetric_mesh(cull, generator) -> None:
    """Symmetric mesh ``X[sigma] = P X``: the mirrored render is the flipped render of the
    same mesh from the same camera, with faces ``sigma(faces)`` (winding reversed) and texture
    points ``points2d[sigma]``."""
    camera, x, faces, perm, image, points2d = mirror_setup(generator)
    out = render_mirrored_texture(camera, x, faces, image, points2d, cull_backfaces=cull)
    ref = render_texture(
        camera.transform_points(x), perm[faces][:, [0, 2, 1]], image, points2d[:, perm],
        cull_backfaces=cull,
    )  # fmt: skip
    assert 0.1 < out.mask.mean() < 0.9
    assert torch.equal(out.mask, ref.mask.flip(-1))
    torch.testing.assert_close(out.image, ref.image.flip(-1), rtol=0, atol=1e-12)


def test_mirrored_texture_points_sample_the_flipped_image(generator) -> None:
    """Symmetric mesh, each vertex textured at its mirror partner's true projection
    ``camera.project(X)[sigma]`` (= the x-flip of its own projection under
    ``camera.mirror()``): every pixel ``p`` of the mirrored render samples the image at the
    flip of ``p``, so the render is ``image.flip(-1)`` inside the mask."""
    camera, x, faces, perm, image, _ = mirror_setup(generator)
    points2d = camera.project(x)[:, perm]
    flipped_uv = camera.mirror().project(x) * x.new_tensor(FLIP[:2])
    torch.testing.assert_close(points2d, flipped_uv, rtol=0, atol=1e-12)
    out = render_mirrored_texture(camera, x, faces, image, points2d)
    assert 0.1 < out.mask.mean() < 0.9
    torch.testing.assert_close(out.image, image.flip(-1) * out.mask[:, None], rtol=0, atol=1e-12)


def test_mirrored_dtype_and_gradients(generator) -> None:
    camera, x, faces, _, image, points2d = mirror_setup(generator, batch=1)
    out32 = render_mirrored_texture(camera.to(dtype=torch.float32), x.float(), faces,
                                    image.float(), points2d.float())  # fmt: skip
    assert out32.image.dtype == torch.float32 and out32.mask.dtype == torch.float32
    points2d = points2d.clone().requires_grad_()
    image = image.clone().requires_grad_()
    out = render_mirrored_texture(camera, x, faces, image, points2d)
    out.image.sum().backward()
    assert points2d.grad.abs().sum() > 0 and image.grad.abs().sum() > 0
    assert torch.isfinite(points2d.grad).all()
