"""Lambertian shading against its formula, and the preview render of a sphere against the
analytic shading of the sphere's visible hemisphere."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

from ttp.geometry import ShapeError, WeakPerspectiveCamera, so3_exp
from ttp.render import lambertian, rasterize, render_shaded, visible_vertices


def test_lambertian_is_its_formula():
    g = torch.Generator().manual_seed(0)
    normals = torch.nn.functional.normalize(torch.randn(3, 50, 3, generator=g), dim=-1)
    light = torch.nn.functional.normalize(torch.randn(3, 3, generator=g), dim=-1)
    ambient = torch.rand(3, 1, generator=g)
    expected = ambient + (1 - ambient) * (normals @ light[..., None])[..., 0].clamp(min=0)
    torch.testing.assert_close(lambertian(normals, light, ambient), expected)
    one_light = lambertian(normals, light[0], 0.3)
    assert one_light.shape == (3, 50) and float(one_light.min()) >= 0.3 - 1e-7
    with pytest.raises(ShapeError, match="light"):
        lambertian(normals, torch.ones(2, 3), 0.3)


def test_render_shaded_sphere_matches_the_analytic_shading():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    verts = torch.as_tensor(sphere.vertices, dtype=torch.float64)[None]
    faces = torch.as_tensor(sphere.faces)
    rotation = so3_exp(torch.tensor([[0.3, -0.2, 0.5]], dtype=torch.float64))
    camera = WeakPerspectiveCamera(rotation, torch.zeros(1, 2, dtype=torch.float64), 0.8)
    size = 48
    grey, mask = render_shaded(verts, faces, camera, size, ambient=0.2)
    assert grey.shape == mask.shape == (1, size, size)
    centres = (2 * torch.arange(size, dtype=torch.float64) + 1) / size - 1
    y, x = torch.meshgrid(centres, centres, indexing="ij")
    r2 = (x / 0.8) ** 2 + (y / 0.8) ** 2
    inside = r2 < 0.9  # away from the rim, where the mesh and the sphere differ most
    assert bool(mask[0][inside].all()) and not bool(mask[0][r2 > 1.1].any())
    # the visible point's camera-frame normal: the unit vector with negative depth
    normal = torch.stack((x / 0.8, y / 0.8, -(1 - r2).clamp(min=0).sqrt()), -1)
    light = torch.tensor([0.3, -0.5, -0.8], dtype=torch.float64) / math.sqrt(0.98)
    expected = 0.2 + 0.8 * (normal @ light).clamp(min=0)
    error = (grey[0] - expected)[inside].abs()
    assert float(error.max()) < 0.02, float(error.max())


def test_visible_vertices_match_the_z_buffer():
    sphere = trimesh.creation.icosphere(subdivisions=1)
    verts = torch.as_tensor(sphere.vertices, dtype=torch.float32)[None]
    faces = torch.as_tensor(sphere.faces)
    camera = WeakPerspectiveCamera(
        so3_exp(torch.tensor([[0.4, 0.1, -0.3]])), torch.zeros(1, 2), 0.5
    )
    ndc = camera.transform_points(verts)
    fragments = rasterize(ndc, faces, 64)
    visible = visible_vertices(fragments, faces, 42)
    shown = fragments.face_index[0, ..., 0]
    expected = torch.zeros(42, dtype=torch.bool)
    expected[faces[shown[shown >= 0]].flatten()] = True
    assert torch.equal(visible[0], expected)
    assert 10 < int(visible.sum()) < 32  # a convex mesh seen from one side: about half
    assert visible[0, ndc[0, :, 2].argmin()] and not visible[0, ndc[0, :, 2].argmax()]


def test_a_light_of_the_wrong_length_is_named():
    with pytest.raises(ShapeError, match="light"):
        lambertian(torch.ones(1, 2, 3), torch.ones(4), 0.3)
