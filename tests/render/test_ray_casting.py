"""ttp.render against trimesh ray casting on closed meshes seen by weak-perspective cameras.

Reference: ``trimesh.ray.ray_triangle.RayMeshIntersector`` (see ``render_reference.RayCaster``):
one +z ray per pixel centre gives the true silhouette and nearest depth; one -z ray from just in
front of each vertex, ignoring the faces around that vertex, gives its true visibility. Meshes:
an icosphere, a torus (self-occluding), two interpenetrating spheres, and the bird template
(shared data), normalised, under random rotations, projected with
``WeakPerspectiveCamera.transform_points``.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from render_builders import bird, projected, sphere, torus, two_spheres
from render_reference import RayCaster

from ttp.geometry import face_normals
from ttp.render import rasterize, vertex_visibility

MESHES = ["sphere", "torus", "two_spheres", "bird"]


@pytest.fixture(params=MESHES)
def mesh(request: pytest.FixtureRequest) -> tuple[str, torch.Tensor, torch.Tensor]:
    name = request.param
    if name == "bird":
        verts, faces = bird(request.getfixturevalue("shared_data"))
    else:
        verts, faces = {"sphere": sphere, "torus": torus, "two_spheres": two_spheres}[name]()
    return name, verts, faces


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_zbuffer_matches_ray_casting(mesh) -> None:
    name, verts, faces = mesh
    height, width = 72, 96
    seed = MESHES.index(name)
    ndc, _ = projected(verts, 2, generator=torch.Generator().manual_seed(seed))
    plain = rasterize(ndc, faces, (height, width))
    culled = rasterize(ndc, faces, (height, width), cull_backfaces=True)
    for b in range(ndc.shape[0]):
        hit, depth = RayCaster(ndc[b], faces).zbuffer(height, width)
        for fragments in (plain, culled):  # a closed mesh: culling changes nothing visible
            covered = fragments.foreground[b].numpy()
            assert iou(covered, hit) > 0.99
            both = covered & hit
            z = fragments.depth[b, ..., 0].numpy()
            np.testing.assert_allclose(z[both], depth[both], rtol=0, atol=1e-4)


def test_nearest_faces_face_the_camera(mesh) -> None:
    """Outward (counter-clockwise) faces whose normal points at the camera (-z) are the ones
    kept by ``cull_backfaces``, and on a closed mesh they win every pixel."""
    name, verts, faces = mesh
    ndc, _ = projected(verts, 2, generator=torch.Generator().manual_seed(10 + MESHES.index(name)))
    front = face_normals(ndc, faces)[..., 2] < 0  # (B, F)
    for cull in (False, True):
        fragments = rasterize(ndc, faces, 64, cull_backfaces=cull)
        for b in range(ndc.shape[0]):
            seen = fragments.face_index[b, ..., 0]
            assert front[b, seen[seen >= 0]].all()


_VISIBILITY: dict[str, tuple[np.ndarray, np.ndarray]] = {}


def visibility_and_truth(name: str, verts: torch.Tensor, faces: torch.Tensor):
    """``(vertex_visibility, ray-cast truth)``, (8, N) each, 96 px, computed once per mesh."""
    if name not in _VISIBILITY:
        seed = 20 + MESHES.index(name)
        ndc, _ = projected(verts, 8, generator=torch.Generator().manual_seed(seed))
        visible = vertex_visibility(ndc, faces, 96).numpy()
        truth = np.stack([RayCaster(ndc[b], faces).vertex_visible() for b in range(len(ndc))])
        _VISIBILITY[name] = visible, truth
    return _VISIBILITY[name]


def test_vertex_visibility_matches_ray_casting(mesh) -> None:
    name, verts, faces = mesh
    visible, truth = visibility_and_truth(name, verts, faces)
    agreement = (visible == truth).mean()
    assert agreement > 0.97, f"{name}: visibility agrees with ray casting on {agreement:.4f}"


def test_vertex_visibility_roughly_matches_ray_casting(mesh) -> None:
    """Beyond agreement: the visible fraction of a closed mesh is about a half."""
    name, verts, faces = mesh
    visible, _ = visibility_and_truth(name, verts, faces)
    assert 0.3 < visible.mean() < 0.8


def test_closed_option_gives_the_same_visibility(mesh) -> None:
    """On closed meshes skipping back faces as occluders changes nothing."""
    name, verts, faces = mesh
    ndc, _ = projected(verts, 4, generator=torch.Generator().manual_seed(30 + MESHES.index(name)))
    for size in (32, 96):
        assert torch.equal(
            vertex_visibility(ndc, faces, size, closed=True), vertex_visibility(ndc, faces, size)
        )
