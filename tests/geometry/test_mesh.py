"""Tests for ttp.geometry.mesh.

References: trimesh (``load(process=False)``, ``edges_unique``, ``vertex_neighbors``,
``face_normals``, ``area_faces``, ``volume``, ``remesh.subdivide_loop``) on the real bird
template, numpy twins written here, and hand-computed values on tiny meshes.

trimesh's ``Trimesh.vertex_normals`` are *angle*-weighted (``geometry.weighted_vertex_normals``
with ``face_angles``), while ``ttp.geometry.vertex_normals`` is documented as *area*-weighted, so
the bird's vertex normals are compared with the same trimesh routine fed face areas as the
weights, and with a numpy area-weighted twin.

trimesh's Loop boundary rule for even vertices sums every neighbour that is a boundary vertex
(also across an interior edge, e.g. a square's diagonal), not only the two neighbours along
boundary edges; so the open-mesh rules are checked against hand-computed values instead.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from ttp.geometry import (
    LoopSubdivision,
    ShapeError,
    face_areas,
    face_normals,
    keypoint_matrix,
    load_keypoints,
    load_mesh,
    loop_subdivide,
    mesh_edges,
    normalize_verts,
    save_mesh,
    save_points,
    vertex_adjacency,
    vertex_normals,
)

BIRD_N, BIRD_F = 642, 1280

CUB_PART_NAMES = [
    "Back", "Beak", "Belly", "Breast", "Crown", "FHead", "REye", "RLeg", "RWing",
    "Nape", "LEye", "LLeg", "LWing", "Tail", "Throat",
]  # fmt: skip


# ---------------------------------------------------------------------------------------------
# inputs


def _icosphere_mesh() -> tuple[torch.Tensor, torch.Tensor]:
    sphere = trimesh.creation.icosphere(subdivisions=1)
    return torch.as_tensor(sphere.vertices), torch.as_tensor(sphere.faces, dtype=torch.int64)


@pytest.fixture(scope="module")
def bird_trimesh() -> trimesh.Trimesh:
    from builders import shared_data_dir

    path = shared_data_dir() / "templates" / "bird.obj"
    if not path.is_file():
        pytest.skip(f"bird template not found at {path} (set TTP_SHARED_DATA)")
    return trimesh.load(path, process=False)


@pytest.fixture
def bird(shared_data, bird_trimesh) -> tuple[torch.Tensor, torch.Tensor]:
    """The bird template, float64 verts (642, 3) and int64 faces (1280, 3)."""
    return load_mesh(shared_data / "templates" / "bird.obj", dtype=torch.float64)


def tetrahedron(dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """A closed, outward-oriented, irregular tetrahedron (4 verts, 4 faces)."""
    verts = torch.tensor(
        [[0.1, -0.2, 0.05], [1.2, 0.1, -0.1], [0.2, 0.9, 0.15], [0.3, 0.25, 1.1]], dtype=dtype
    )
    faces = torch.tensor([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    return verts, faces


def signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed mesh; positive when faces are counter-clockwise outside."""
    a, b, c = (verts[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def numpy_area_weighted_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    cross = np.cross(
        verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]]
    )
    summed = np.zeros_like(verts)
    for k in range(3):
        np.add.at(summed, faces[:, k], cross)
    norm = np.linalg.norm(summed, axis=1, keepdims=True)
    return np.where(norm > 0, summed / np.where(norm > 0, norm, 1.0), 0.0)


def dense(sparse: torch.Tensor) -> np.ndarray:
    return sparse.to_dense().cpu().double().numpy()


# ---------------------------------------------------------------------------------------------
# load_mesh


def test_load_mesh_bird(shared_data, bird_trimesh, dtype, device):
    verts, faces = load_mesh(shared_data / "templates" / "bird.obj", dtype=dtype, device=device)
    assert verts.shape == (BIRD_N, 3) and faces.shape == (BIRD_F, 3)
    assert verts.dtype == dtype and faces.dtype == torch.int64
    assert verts.device == device and faces.device == device
    assert verts.is_contiguous() and faces.is_contiguous()
    # vertex order kept: identical to trimesh with process=False
    np.testing.assert_array_equal(faces.cpu().numpy(), bird_trimesh.faces)
    np.testing.assert_allclose(
        verts.cpu().double().numpy(), bird_trimesh.vertices, rtol=0,
        atol=0 if dtype == torch.float64 else 1e-7,
    )  # fmt: skip


def test_load_mesh_defaults_and_str_path(shared_data):
    verts, faces = load_mesh(str(shared_data / "templates" / "bird.obj"))
    assert verts.dtype == torch.float32 and verts.device.type == "cpu"
    assert faces.dtype == torch.int64 and faces.shape == (BIRD_F, 3)


def test_load_mesh_spot_keeps_the_file_positions(shared_data):
    # maintain_order keeps the 2930 `v` lines of the file (no copies along UV seams), so
    # vertex indices are the file's own.
    verts, faces = load_mesh(shared_data / "templates" / "spot.obj", dtype=torch.float64)
    first = next(
        line
        for line in (shared_data / "templates" / "spot.obj").read_text().splitlines()
        if line.startswith("v ")
    )
    assert verts.shape == (2930, 3) and faces.shape == (5856, 3)
    assert int(faces.max()) == 2929 and int(faces.min()) == 0
    assert verts[0].tolist() == [float(x) for x in first.split()[1:4]]


def test_load_mesh_missing_file(tmp_path):
    missing = tmp_path / "nope.obj"
    with pytest.raises(FileNotFoundError, match=r"path: no mesh file at .*nope\.obj"):
        load_mesh(missing)
    with pytest.raises(FileNotFoundError, match="path: no mesh file"):
        load_mesh(tmp_path)  # a directory is not a mesh file


def test_load_mesh_without_faces(tmp_path):
    path = tmp_path / "points.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ValueError, match="holds no triangle mesh"):
        load_mesh(path)


def test_load_mesh_small_obj(tmp_path):
    path = tmp_path / "quad.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 4 3 2\n")
    verts, faces = load_mesh(path, dtype=torch.float64)
    torch.testing.assert_close(
        verts, torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=torch.float64)
    )
    torch.testing.assert_close(faces, torch.tensor([[0, 1, 2], [3, 2, 1]]))  # 0-based


@pytest.mark.parametrize("suffix", ["obj", "ply", "off"])
def test_save_mesh_round_trip(tmp_path, suffix):
    """What save_mesh writes, load_mesh reads back: the same vertices in the same order (to
    the format's precision) and the same faces; the write leaves no temporary file."""
    verts, faces = _icosphere_mesh()
    verts = verts + 0.01 * torch.arange(len(verts), dtype=verts.dtype)[:, None]  # no symmetry
    path = tmp_path / f"mesh.{suffix}"
    save_mesh(path, verts, faces)
    loaded, loaded_faces = load_mesh(path, dtype=torch.float64)
    torch.testing.assert_close(loaded, verts.double(), atol=1e-6, rtol=0)
    assert torch.equal(loaded_faces, faces)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_save_mesh_errors(tmp_path):
    verts, faces = _icosphere_mesh()
    with pytest.raises(ValueError, match=r"faces: indices must be below"):
        save_mesh(tmp_path / "m.obj", verts, faces + len(verts))
    with pytest.raises(ShapeError, match=r"verts"):
        save_mesh(tmp_path / "m.obj", verts[None], faces)
    with pytest.raises(ValueError, match=r"path: trimesh cannot write 'xyz' files"):
        save_mesh(tmp_path / "m.xyz", verts, faces)
    assert list(tmp_path.iterdir()) == []


def test_load_mesh_keeps_unreferenced_vertices(tmp_path):
    # the docstring promises that vertex indices in the file stay valid (keypoints refer to
    # them): an unreferenced vertex 0 must neither vanish nor shift the others
    path = tmp_path / "tri.obj"
    path.write_text("v 5 5 5\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 2 3 4\n")
    verts, faces = load_mesh(path, dtype=torch.float64)
    torch.testing.assert_close(
        verts, torch.tensor([[5, 5, 5], [0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.float64)
    )
    torch.testing.assert_close(faces, torch.tensor([[1, 2, 3]]))


# ---------------------------------------------------------------------------------------------
# normalize_verts


def test_normalize_verts_docstring_example():
    v = normalize_verts(torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]))
    torch.testing.assert_close(v, torch.tensor([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))


def test_normalize_verts_bird(bird, dtype, tol):
    verts = bird[0].to(dtype)
    out = normalize_verts(verts)
    assert out.shape == verts.shape and out.dtype == dtype
    torch.testing.assert_close(out.mean(0), torch.zeros(3, dtype=dtype), atol=tol["atol"], rtol=0)
    rms = out.pow(2).sum(-1).mean().sqrt()
    torch.testing.assert_close(rms, torch.tensor(1.0, dtype=dtype), **tol)
    # numpy twin
    v = bird[0].numpy()
    c = v - v.mean(0)
    ref = c / np.sqrt((c**2).sum(1).mean())
    atol = 1e-12 if dtype == torch.float64 else 1e-6
    np.testing.assert_allclose(out.double().numpy(), ref, atol=atol, rtol=0)
    # the raw template is not normalised (README: flattened std 0.169)
    assert abs(float(bird[0].pow(2).sum(-1).mean().sqrt()) - 1.0) > 0.1


def test_normalize_verts_similarity_invariant(generator):
    v = torch.randn(50, 3, generator=generator, dtype=torch.float64)
    moved = 3.7 * v + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    torch.testing.assert_close(normalize_verts(moved), normalize_verts(v))


def test_normalize_verts_batched_equals_looped(generator):
    v = torch.randn(2, 3, 40, 3, generator=generator, dtype=torch.float64)
    v = v * torch.rand(2, 3, 1, 1, generator=generator, dtype=torch.float64) * 5
    out = normalize_verts(v)
    assert out.shape == (2, 3, 40, 3)
    for i in range(2):
        for j in range(3):
            torch.testing.assert_close(out[i, j], normalize_verts(v[i, j]))
    torch.testing.assert_close(normalize_verts(v[0]), out[0])


def test_normalize_verts_coincident_vertices():
    v = torch.tensor([[1.5, -2.0, 0.25]], dtype=torch.float64).repeat(7, 1).requires_grad_(True)
    out = normalize_verts(v)
    torch.testing.assert_close(out, torch.zeros(7, 3, dtype=torch.float64), atol=0, rtol=0)
    (out * torch.arange(21, dtype=torch.float64).reshape(7, 3)).sum().backward()
    assert torch.isfinite(v.grad).all()
    # a single vertex is the same singular case
    single = torch.ones(1, 3, requires_grad=True)
    normalize_verts(single).sum().backward()
    assert torch.isfinite(single.grad).all()


def test_normalize_verts_gradcheck(generator):
    v = torch.randn(6, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(normalize_verts, (v,))
    assert torch.autograd.gradgradcheck(normalize_verts, (v,))


def test_normalize_verts_errors():
    with pytest.raises(ShapeError, match=r"verts: expected shape \(\.\.\., \*, 3\), got \(5, 2\)"):
        normalize_verts(torch.zeros(5, 2))
    with pytest.raises(TypeError, match="verts: expected a floating-point tensor"):
        normalize_verts(torch.zeros(5, 3, dtype=torch.int64))
    with pytest.raises(TypeError, match=r"verts: expected a torch\.Tensor, got ndarray"):
        normalize_verts(np.zeros((5, 3)))


# ---------------------------------------------------------------------------------------------
# mesh_edges / vertex_adjacency


def test_mesh_edges_docstring_example():
    edges = mesh_edges(torch.tensor([[0, 1, 2], [0, 2, 3]]))
    torch.testing.assert_close(edges, torch.tensor([[0, 1], [0, 2], [0, 3], [1, 2], [2, 3]]))


def test_mesh_edges_bird(bird, bird_trimesh):
    verts, faces = bird
    edges = mesh_edges(faces)
    n, f, e = verts.shape[0], faces.shape[0], edges.shape[0]
    assert edges.dtype == torch.int64 and edges.shape == (1920, 2)
    assert 2 * e == 3 * f  # closed triangle mesh: every edge in two faces
    assert n - e + f == 2  # genus 0
    assert (edges[:, 0] < edges[:, 1]).all()
    assert torch.unique(edges, dim=0).shape[0] == e
    # sorted lexicographically
    keys = edges[:, 0] * n + edges[:, 1]
    assert (keys[1:] > keys[:-1]).all()
    ours = {tuple(r) for r in edges.tolist()}
    theirs = {tuple(sorted(r)) for r in bird_trimesh.edges_unique.tolist()}
    assert ours == theirs


def test_mesh_edges_every_face_edge_present(bird):
    faces = bird[1]
    edges = {tuple(r) for r in mesh_edges(faces).tolist()}
    for a, b, c in faces.tolist()[:200]:
        for i, j in ((a, b), (b, c), (c, a)):
            assert (min(i, j), max(i, j)) in edges


def test_vertex_adjacency_docstring_example():
    A = vertex_adjacency(torch.tensor([[0, 1, 2]]), 4)
    expected = torch.tensor(
        [[0.0, 1.0, 1.0, 0.0], [1.0, 0.0, 1.0, 0.0], [1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]
    )
    torch.testing.assert_close(A.to_dense(), expected)


def test_vertex_adjacency_bird(bird, bird_trimesh):
    verts, faces = bird
    A = vertex_adjacency(faces, verts.shape[0])
    assert A.is_sparse and A.is_coalesced() and A.shape == (BIRD_N, BIRD_N)
    assert A._nnz() == 2 * 1920
    D = dense(A)
    np.testing.assert_array_equal(D, D.T)
    assert set(np.unique(D)) == {0.0, 1.0}
    assert (np.diag(D) == 0).all()
    degree = A.sum(1).to_dense().numpy()
    neighbours = bird_trimesh.vertex_neighbors
    np.testing.assert_array_equal(degree, [len(set(nb)) for nb in neighbours])
    for i in range(BIRD_N):
        assert set(np.nonzero(D[i])[0].tolist()) == set(neighbours[i]), i


def test_vertex_adjacency_isolated_vertices():
    A = vertex_adjacency(torch.tensor([[0, 1, 2], [0, 2, 3]]), 6)
    degree = A.sum(1).to_dense()
    torch.testing.assert_close(degree, torch.tensor([3.0, 2.0, 3.0, 2.0, 0.0, 0.0]))


def test_vertex_adjacency_index_errors():
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    with pytest.raises(ValueError, match="faces: indices must be below the number of vertices 3"):
        vertex_adjacency(faces, 3)
    with pytest.raises(ValueError, match="faces: indices must be non-negative, got -1"):
        vertex_adjacency(torch.tensor([[0, 1, -1]]), 3)


@pytest.mark.parametrize("fn", [mesh_edges, lambda f: vertex_adjacency(f, 10)])
def test_connectivity_face_errors(fn):
    with pytest.raises(TypeError, match="faces: expected an integer tensor, got dtype"):
        fn(torch.tensor([[0.0, 1.0, 2.0]]))
    with pytest.raises(TypeError, match="faces: expected an integer tensor"):
        fn(torch.tensor([[True, False, True]]))
    with pytest.raises(ShapeError, match=r"faces: expected shape \(\*, 3\), got \(1, 4\)"):
        fn(torch.tensor([[0, 1, 2, 3]]))
    with pytest.raises(ShapeError, match=r"faces: expected shape \(\*, 3\), got \(3,\)"):
        fn(torch.tensor([0, 1, 2]))
    with pytest.raises(ValueError, match="faces: indices must be non-negative, got -2"):
        fn(torch.tensor([[0, 1, 2], [-2, 1, 0]]))
    with pytest.raises(TypeError, match=r"faces: expected a torch\.Tensor, got list"):
        fn([[0, 1, 2]])


# ---------------------------------------------------------------------------------------------
# face_normals / face_areas / vertex_normals


def test_face_normals_docstring_example():
    verts = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    faces = torch.tensor([[0, 1, 2]])
    torch.testing.assert_close(face_normals(verts, faces), torch.tensor([[0.0, 0.0, 1.0]]))
    torch.testing.assert_close(face_areas(verts, faces), torch.tensor([0.5]))
    torch.testing.assert_close(vertex_normals(verts, faces), torch.tensor([[0.0, 0.0, 1.0]] * 3))
    # reversing the winding flips the normal
    torch.testing.assert_close(face_normals(verts, faces.flip(1)), torch.tensor([[0.0, 0.0, -1.0]]))


def test_face_normals_and_areas_bird(bird, bird_trimesh, dtype, tol):
    verts, faces = bird[0].to(dtype), bird[1]
    normals, areas = face_normals(verts, faces), face_areas(verts, faces)
    assert normals.shape == (BIRD_F, 3) and areas.shape == (BIRD_F,)
    assert normals.dtype == dtype and areas.dtype == dtype
    atol = 1e-10 if dtype == torch.float64 else 1e-5
    np.testing.assert_allclose(normals.double().numpy(), bird_trimesh.face_normals, atol=atol)
    np.testing.assert_allclose(areas.double().numpy(), bird_trimesh.area_faces, atol=atol * 1e-2)
    torch.testing.assert_close(normals.norm(dim=-1), torch.ones(BIRD_F, dtype=dtype), **tol)


def test_vertex_normals_bird(bird, bird_trimesh, dtype):
    verts, faces = bird[0].to(dtype), bird[1]
    normals = vertex_normals(verts, faces)
    assert normals.shape == (BIRD_N, 3) and normals.dtype == dtype
    atol = 1e-10 if dtype == torch.float64 else 1e-5
    # trimesh's own vertex-normal routine, weighted by face area instead of corner angle
    area_weights = np.repeat(bird_trimesh.area_faces[:, None], 3, axis=1)
    trimesh_area = trimesh.geometry.weighted_vertex_normals(
        BIRD_N, bird_trimesh.faces, bird_trimesh.face_normals, area_weights
    )
    np.testing.assert_allclose(normals.double().numpy(), trimesh_area, atol=atol)
    np.testing.assert_allclose(
        normals.double().numpy(),
        numpy_area_weighted_normals(bird[0].numpy(), bird[1].numpy()),
        atol=atol,
    )
    # the angle-weighted trimesh default is a different (but nearby) estimate
    cos = (normals.double().numpy() * bird_trimesh.vertex_normals).sum(1)
    assert np.median(cos) > 0.99


def test_normals_point_outward(bird, bird_trimesh):
    verts, faces = bird
    normals, areas = face_normals(verts, faces), face_areas(verts, faces)
    centroids = verts[faces].mean(1)
    # divergence theorem: volume = (1/3) sum_f area_f n_f . c_f
    volume = float((normals * centroids).sum(-1).mul(areas).sum() / 3)
    assert volume > 0
    assert volume == pytest.approx(bird_trimesh.volume, rel=1e-10)
    assert volume == pytest.approx(signed_volume(verts.numpy(), faces.numpy()), rel=1e-10)
    # vertex normals point away from the centroid for most vertices of this blob
    vn = vertex_normals(verts, faces)
    outward = ((verts - verts.mean(0)) * vn).sum(-1) > 0
    assert outward.double().mean() > 0.9


def test_normals_tetrahedron_closed_form():
    verts, faces = tetrahedron()
    normals, areas = face_normals(verts, faces), face_areas(verts, faces)
    v = verts.numpy()
    for i, (a, b, c) in enumerate(faces.tolist()):
        cross = np.cross(v[b] - v[a], v[c] - v[a])
        np.testing.assert_allclose(normals[i].numpy(), cross / np.linalg.norm(cross), atol=1e-14)
        assert float(areas[i]) == pytest.approx(0.5 * np.linalg.norm(cross), rel=1e-14)
    # closed surface: the area-weighted normals cancel
    torch.testing.assert_close(
        (normals * areas[:, None]).sum(0), torch.zeros(3, dtype=torch.float64)
    )


@pytest.mark.parametrize("fn", [face_normals, face_areas, vertex_normals])
def test_normals_batched_equals_looped(fn, generator):
    base, faces = tetrahedron()
    verts = base + 0.1 * torch.randn(2, 3, 4, 3, generator=generator, dtype=torch.float64)
    out = fn(verts, faces)
    assert out.shape[:2] == (2, 3)
    for i in range(2):
        for j in range(3):
            torch.testing.assert_close(out[i, j], fn(verts[i, j], faces))
    torch.testing.assert_close(fn(verts[1], faces), out[1])


@pytest.mark.parametrize("fn", [face_normals, face_areas, vertex_normals])
def test_normals_gradcheck(fn):
    verts, faces = tetrahedron()
    verts.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: fn(v, faces), (verts,))


def degenerate_mesh() -> tuple[torch.Tensor, torch.Tensor]:
    """Face 0 is fine; face 1 repeats a vertex; face 2 is collinear; vertex 5 is unreferenced."""
    verts = torch.tensor(
        [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0],
         [9.0, 9.0, 9.0]],
        dtype=torch.float64,
    )  # fmt: skip
    faces = torch.tensor([[0, 1, 2], [1, 1, 2], [0, 3, 4]])
    return verts, faces


def test_degenerate_faces_zero_normal_finite_gradient():
    verts, faces = degenerate_mesh()
    verts.requires_grad_(True)
    normals, areas, vnormals = (
        face_normals(verts, faces),
        face_areas(verts, faces),
        vertex_normals(verts, faces),
    )
    torch.testing.assert_close(
        normals, torch.tensor([[0.0, 0, 1], [0, 0, 0], [0, 0, 0]], dtype=torch.float64)
    )
    torch.testing.assert_close(areas, torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64))
    # vertices 3, 4 touch only the collinear face and 5 no face: zero normals
    torch.testing.assert_close(vnormals[3:], torch.zeros(3, 3, dtype=torch.float64))
    torch.testing.assert_close(vnormals[:3], torch.tensor([[0.0, 0.0, 1.0]] * 3).double())
    for out in (normals, areas, vnormals):
        (grad,) = torch.autograd.grad(out.sum() + (out * out).sum(), verts)
        assert torch.isfinite(grad).all()


def test_face_areas_gradient_is_analytic():
    # d area / d v2 for the triangle (0,0,0), (1,0,0), (0,h,0) is (0, 1/2, 0)
    verts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 0.7, 0]], dtype=torch.float64)
    verts.requires_grad_(True)
    face_areas(verts, torch.tensor([[0, 1, 2]])).sum().backward()
    torch.testing.assert_close(verts.grad[2], torch.tensor([0.0, 0.5, 0.0], dtype=torch.float64))


@pytest.mark.parametrize("fn", [face_normals, face_areas, vertex_normals, loop_subdivide])
def test_mesh_argument_errors(fn):
    verts, faces = tetrahedron()
    too_big = "faces: indices must be below the number of vertices 4, got 4"
    with pytest.raises(ValueError, match=too_big):
        fn(verts, torch.tensor([[0, 1, 4]]))
    with pytest.raises(ValueError, match="faces: indices must be non-negative, got -1"):
        fn(verts, torch.tensor([[0, 1, -1]]))
    with pytest.raises(
        TypeError, match=r"faces: expected an integer tensor, got dtype torch\.float"
    ):
        fn(verts, faces.double())
    with pytest.raises(ShapeError, match=r"faces: expected shape \(\*, 3\), got \(4, 2\)"):
        fn(verts, faces[:, :2])
    with pytest.raises(ShapeError, match=r"verts: expected shape \(\.\.\., \*, 3\), got \(4, 2\)"):
        fn(verts[:, :2], faces)
    with pytest.raises(TypeError, match="verts: expected a floating-point tensor"):
        fn(verts.long(), faces)
    with pytest.raises(TypeError, match=r"verts: expected a torch\.Tensor, got ndarray"):
        fn(verts.numpy(), faces)
    with pytest.raises(TypeError, match="faces: expected device meta like verts, got cpu"):
        fn(verts.to("meta"), faces)


# ---------------------------------------------------------------------------------------------
# loop_subdivide: against trimesh on the closed bird


@pytest.fixture(scope="module")
def bird_subdivided(bird_trimesh):
    """(ttp LoopSubdivision in float64, trimesh verts, trimesh faces, ttp edges, bird)."""
    verts = torch.as_tensor(bird_trimesh.vertices, dtype=torch.float64)
    faces = torch.as_tensor(bird_trimesh.faces, dtype=torch.int64)
    ours = loop_subdivide(verts, faces)
    tv, tf = trimesh.remesh.subdivide_loop(bird_trimesh.vertices, bird_trimesh.faces)
    return ours, tv, tf, mesh_edges(faces), (verts, faces)


def _trimesh_odd_edges(faces: np.ndarray) -> np.ndarray:
    """The edge (i < j) of each odd vertex of trimesh's subdivide_loop, in its order."""
    edges = trimesh.geometry.faces_to_edges(faces)
    edges.sort(axis=1)
    unique, _ = trimesh.grouping.unique_rows(edges)
    return edges[unique]


def test_loop_bird_shapes(bird_subdivided):
    ours, tv, tf, edges, _ = bird_subdivided
    assert isinstance(ours, LoopSubdivision)
    e = edges.shape[0]
    assert ours.verts.shape == (BIRD_N + e, 3) == tv.shape
    assert ours.faces.shape == (4 * BIRD_F, 3) == tf.shape
    assert ours.faces.dtype == torch.int64 and ours.verts.dtype == torch.float64
    assert ours.weights.shape == (BIRD_N + e, BIRD_N) and ours.weights.is_sparse
    # the subdivided closed mesh is closed again: V - E + F = 2
    assert ours.verts.shape[0] - mesh_edges(ours.faces).shape[0] + ours.faces.shape[0] == 2


def test_loop_bird_even_vertices_match_trimesh(bird_subdivided):
    ours, tv, _, _, (verts, _) = bird_subdivided
    np.testing.assert_allclose(ours.verts[:BIRD_N].numpy(), tv[:BIRD_N], atol=1e-10, rtol=0)
    # and they did move (Loop smooths the original vertices)
    assert (ours.verts[:BIRD_N] - verts).abs().max() > 1e-4


def test_loop_bird_odd_vertices_match_trimesh(bird_subdivided):
    ours, tv, _, edges, _ = bird_subdivided
    odd_ours = ours.verts[BIRD_N:].numpy()
    odd_theirs = tv[BIRD_N:]
    # as sets (order-free)
    np.testing.assert_allclose(
        np.array(sorted(map(tuple, odd_ours))), np.array(sorted(map(tuple, odd_theirs))), atol=1e-10
    )
    # matched by edge: ttp's odd vertex n + e sits on mesh_edges(faces)[e]
    their_edges = _trimesh_odd_edges(np.asarray(bird_subdivided[4][1]))
    lookup = {tuple(e): i for i, e in enumerate(their_edges.tolist())}
    order = np.array([lookup[tuple(e)] for e in edges.tolist()])
    np.testing.assert_allclose(odd_ours, odd_theirs[order], atol=1e-10, rtol=0)


def test_loop_bird_faces_match_trimesh(bird_subdivided):
    ours, _, tf, edges, (_, faces) = bird_subdivided
    # trimesh vertex id -> ttp vertex id
    their_edges = _trimesh_odd_edges(faces.numpy())
    ours_of_edge = {tuple(e): BIRD_N + i for i, e in enumerate(edges.tolist())}
    remap = np.concatenate(
        [np.arange(BIRD_N), [ours_of_edge[tuple(e)] for e in their_edges.tolist()]]
    )
    theirs = remap[tf]

    def canonical(tri):  # cyclic rotation putting the smallest index first (keeps winding)
        k = int(np.argmin(tri))
        return tuple(np.roll(tri, -k).tolist())

    assert [canonical(t) for t in ours.faces.numpy()] == [canonical(t) for t in theirs]


def test_loop_bird_face_layout(bird_subdivided):
    ours, _, _, edges, (_, faces) = bird_subdivided
    # face f is split into 4f .. 4f+3; the first three keep corners a, b, c
    new = ours.faces.reshape(BIRD_F, 4, 3)
    torch.testing.assert_close(new[:, :3, 0], faces)
    assert (new[:, 3] >= BIRD_N).all()  # the middle face uses only odd vertices
    # odd vertex n + e is on edge e: every new edge from a corner ends at one of its edges
    edge_set = {tuple(e) for e in edges.tolist()}
    for f in range(0, BIRD_F, 37):
        a, b, c = faces[f].tolist()
        ab, ca = new[f, 0, 1].item() - BIRD_N, new[f, 0, 2].item() - BIRD_N
        assert tuple(edges[ab].tolist()) == (min(a, b), max(a, b)) in edge_set
        assert tuple(edges[ca].tolist()) == (min(c, a), max(c, a))


def test_loop_bird_orientation_kept(bird_subdivided):
    ours, _, _, _, (verts, faces) = bird_subdivided
    before = signed_volume(verts.numpy(), faces.numpy())
    after = signed_volume(ours.verts.numpy(), ours.faces.numpy())
    assert before > 0 and after > 0
    # Loop shrinks a convex-ish blob a little, never flips it
    assert 0.8 * before < after < before
    # every new face normal agrees with the normal of its parent face
    parent = face_normals(verts, faces).repeat_interleave(4, dim=0)
    child = face_normals(ours.verts, ours.faces)
    assert ((parent * child).sum(-1) > 0).double().mean() > 0.99


def test_loop_bird_weights(bird_subdivided):
    ours, _, _, _, (verts, _) = bird_subdivided
    W = ours.weights
    assert W.dtype == torch.float64 and W.is_coalesced()
    rows = torch.sparse.sum(W, dim=1).to_dense()
    torch.testing.assert_close(rows, torch.ones(W.shape[0], dtype=torch.float64))
    assert (W.values() > 0).all()
    torch.testing.assert_close(torch.sparse.mm(W, verts), ours.verts, atol=1e-12, rtol=0)
    # an odd vertex on an interior edge has 4 stencil entries (3/8, 3/8, 1/8, 1/8)
    Wd = W.to_dense()
    odd = Wd[BIRD_N + 5]
    assert sorted(odd[odd != 0].tolist()) == [0.125, 0.125, 0.375, 0.375]


def test_loop_attribute_transfer(bird_subdivided, generator):
    ours, _, _, _, (_, faces) = bird_subdivided
    other = torch.randn(BIRD_N, 3, generator=generator, dtype=torch.float64)
    transferred = torch.sparse.mm(ours.weights, other)
    torch.testing.assert_close(transferred, loop_subdivide(other, faces).verts)
    # an attribute of another width (colours + UV): each column is subdivided independently
    attr = torch.randn(BIRD_N, 5, generator=generator, dtype=torch.float64)
    out = torch.sparse.mm(ours.weights, attr)
    torch.testing.assert_close(out[:, :3], loop_subdivide(attr[:, :3], faces).verts)
    torch.testing.assert_close(out[:, 2:], loop_subdivide(attr[:, 2:], faces).verts)


def test_loop_batched_equals_looped(bird, generator):
    verts, faces = bird
    batch = verts + 0.01 * torch.randn(2, 3, BIRD_N, 3, generator=generator, dtype=verts.dtype)
    out = loop_subdivide(batch, faces)
    assert out.verts.shape == (2, 3, BIRD_N + 1920, 3)
    for i in range(2):
        for j in range(3):
            torch.testing.assert_close(out.verts[i, j], loop_subdivide(batch[i, j], faces).verts)
    two = loop_subdivide(batch[0], faces)
    assert two.verts.shape == (3, BIRD_N + 1920, 3)
    torch.testing.assert_close(two.verts, out.verts[0])
    torch.testing.assert_close(out.faces, two.faces)


def test_loop_dtype_and_device(bird, dtype, device):
    verts, faces = bird[0].to(dtype=dtype, device=device), bird[1].to(device)
    out = loop_subdivide(verts, faces)
    assert out.verts.dtype == dtype and out.weights.dtype == dtype
    assert out.verts.device == device and out.faces.device == device
    assert out.weights.device == device


def test_loop_gradient(bird, generator):
    verts, faces = bird
    verts = verts.clone().requires_grad_(True)
    out = loop_subdivide(verts, faces)
    w = torch.randn(out.verts.shape, generator=generator, dtype=torch.float64)
    (out.verts * w).sum().backward()
    assert verts.grad is not None and torch.isfinite(verts.grad).all()
    # the map is linear: the gradient is W^T w
    torch.testing.assert_close(verts.grad, torch.sparse.mm(out.weights.t(), w))


def test_loop_gradcheck():
    verts, faces = tetrahedron()
    verts = verts[None].repeat(2, 1, 1).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: loop_subdivide(v, faces).verts, (verts,))


def test_loop_tetrahedron_closed_form():
    # valence 3: beta = (5/8 - (3/8 + 1/4 cos(2 pi / 3))^2) / 3 = 3/16
    verts, faces = tetrahedron()
    out = loop_subdivide(verts, faces)
    v = verts.numpy()
    beta = 3.0 / 16.0
    for i in range(4):
        others = v[[j for j in range(4) if j != i]].sum(0)
        np.testing.assert_allclose(out.verts[i].numpy(), (1 - 3 * beta) * v[i] + beta * others)
    # every edge (a, b) of a tetrahedron has the other two vertices as its opposites
    for e, (a, b) in enumerate(mesh_edges(faces).tolist()):
        c, d = (j for j in range(4) if j not in (a, b))
        expected = 0.375 * (v[a] + v[b]) + 0.125 * (v[c] + v[d])
        np.testing.assert_allclose(out.verts[4 + e].numpy(), expected, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# loop_subdivide: boundary rules on small open meshes (hand-computed)


def test_loop_single_triangle():
    verts = torch.tensor([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 8.0, 2.0]], dtype=torch.float64)
    faces = torch.tensor([[0, 1, 2]])
    out = loop_subdivide(verts, faces)
    # mesh_edges: (0,1), (0,2), (1,2); every edge and vertex is on the boundary
    expected = torch.tensor(
        [
            [0.5, 1.0, 0.25],  # 3/4 v0 + 1/8 (v1 + v2)
            [3.0, 1.0, 0.25],  # 3/4 v1 + 1/8 (v0 + v2)
            [0.5, 6.0, 1.5],  # 3/4 v2 + 1/8 (v0 + v1)
            [2.0, 0.0, 0.0],  # midpoint (0, 1)
            [0.0, 4.0, 1.0],  # midpoint (0, 2)
            [2.0, 4.0, 1.0],  # midpoint (1, 2)
        ],
        dtype=torch.float64,
    )
    torch.testing.assert_close(out.verts, expected, atol=1e-15, rtol=0)
    # faces: (a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca) with ab=3, ca=4, bc=5
    torch.testing.assert_close(
        out.faces, torch.tensor([[0, 3, 4], [1, 5, 3], [2, 4, 5], [3, 5, 4]])
    )
    # all four children face +z like the parent (normal of (0,1,2) has positive z)
    assert (face_normals(out.verts, out.faces)[:, 2] > 0).all()


def test_loop_square_of_two_triangles():
    verts = torch.tensor(
        [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.0, 2.0, 1.0], [0.0, 2.0, 0.0]], dtype=torch.float64
    )
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    out = loop_subdivide(verts, faces)
    # edges: (0,1), (0,2) interior diagonal, (0,3), (1,2), (2,3)
    torch.testing.assert_close(
        mesh_edges(faces), torch.tensor([[0, 1], [0, 2], [0, 3], [1, 2], [2, 3]])
    )
    expected = torch.tensor(
        [
            # even: all four are boundary vertices: 3/4 v + 1/8 (two boundary-edge neighbours);
            # the diagonal neighbour does not count, although it is a boundary vertex too
            [0.25, 0.25, 0.0],  # 3/4 v0 + 1/8 (v1 + v3)
            [1.75, 0.25, 0.125],  # 3/4 v1 + 1/8 (v0 + v2)
            [1.75, 1.75, 0.75],  # 3/4 v2 + 1/8 (v1 + v3)
            [0.25, 1.75, 0.125],  # 3/4 v3 + 1/8 (v0 + v2)
            # odd
            [1.0, 0.0, 0.0],  # midpoint (0, 1)
            [1.0, 1.0, 0.375],  # interior (0, 2): 3/8 (v0 + v2) + 1/8 (v1 + v3)
            [0.0, 1.0, 0.0],  # midpoint (0, 3)
            [2.0, 1.0, 0.5],  # midpoint (1, 2)
            [1.0, 2.0, 0.5],  # midpoint (2, 3)
        ],
        dtype=torch.float64,
    )
    torch.testing.assert_close(out.verts, expected, atol=1e-15, rtol=0)
    assert out.faces.shape == (8, 3)
    rows = torch.sparse.sum(out.weights, dim=1).to_dense()
    torch.testing.assert_close(rows, torch.ones(9, dtype=torch.float64))


def test_loop_open_fan_interior_vertex():
    # a hexagonal fan: the centre is interior (valence 6), the rim is boundary
    angles = torch.arange(6, dtype=torch.float64) * (torch.pi / 3)
    rim = torch.stack((angles.cos(), angles.sin(), torch.zeros(6, dtype=torch.float64)), -1)
    centre = torch.tensor([[0.0, 0.0, 0.6]], dtype=torch.float64)
    verts = torch.cat((centre, rim))
    faces = torch.tensor([[0, 1 + i, 1 + (i + 1) % 6] for i in range(6)])
    out = loop_subdivide(verts, faces)
    beta = (0.625 - (0.375 + 0.25 * np.cos(2 * np.pi / 6)) ** 2) / 6  # = 1/16
    assert beta == pytest.approx(1 / 16)
    expected_centre = (1 - 6 * beta) * verts[0] + beta * rim.sum(0)
    torch.testing.assert_close(out.verts[0], expected_centre)
    # a rim vertex: 3/4 v + 1/8 (its two rim neighbours); the centre does not count
    torch.testing.assert_close(out.verts[1], 0.75 * rim[0] + 0.125 * (rim[1] + rim[5]))
    # a spoke (0, 1) is interior: opposites are rim vertices 2 and 6
    spoke = {tuple(e): i for i, e in enumerate(mesh_edges(faces).tolist())}[(0, 1)]
    torch.testing.assert_close(
        out.verts[7 + spoke], 0.375 * (verts[0] + verts[1]) + 0.125 * (verts[2] + verts[6])
    )


def test_loop_spot_runs(shared_data):
    verts, faces = load_mesh(shared_data / "templates" / "spot.obj", dtype=torch.float64)
    out = loop_subdivide(verts, faces)
    e = mesh_edges(faces).shape[0]
    assert out.verts.shape == (2930 + e, 3) and out.faces.shape == (4 * 5856, 3)
    assert torch.isfinite(out.verts).all()
    assert int(out.faces.max()) == 2930 + e - 1
    # the odd vertices lie within the bounding box of the mesh
    lo, hi = verts.min(0).values, verts.max(0).values
    assert ((out.verts[2930:] >= lo - 1e-12) & (out.verts[2930:] <= hi + 1e-12)).all()


def test_loop_spot_weights_are_affine(shared_data):
    # Loop's rules are affine combinations: rows sum to one, so subdividing a translated mesh
    # gives the translated subdivision. Spot has 4 vertices where two UV seams meet, each with
    # four boundary edges.
    verts, faces = load_mesh(shared_data / "templates" / "spot.obj", dtype=torch.float64)
    out = loop_subdivide(verts, faces)
    rows = torch.sparse.sum(out.weights, dim=1).to_dense()
    bad = torch.nonzero((rows - 1).abs() > 1e-12).ravel().tolist()
    assert bad == [], f"rows not summing to 1: {bad}, sums {rows[bad].tolist()}"
    shift = torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64)
    moved = loop_subdivide(verts + shift, faces).verts
    torch.testing.assert_close(moved, out.verts + shift)


def test_loop_bowtie_vertex_is_affine():
    # two triangles meeting at vertex 0 only: vertex 0 has four boundary edges. Whatever rule
    # is used there, it must be an affine combination (translation-equivariant).
    verts = torch.tensor(
        [[0.0, 0.0, 0.0], [1.0, 0.2, 0.0], [1.0, -0.2, 0.1], [-1.0, 0.3, 0.0], [-1.0, -0.3, 0.2]],
        dtype=torch.float64,
    )
    faces = torch.tensor([[0, 1, 2], [0, 3, 4]])
    out = loop_subdivide(verts, faces)
    rows = torch.sparse.sum(out.weights, dim=1).to_dense()
    torch.testing.assert_close(rows, torch.ones(rows.shape[0], dtype=torch.float64))
    shift = torch.tensor([10.0, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(loop_subdivide(verts + shift, faces).verts, out.verts + shift)


# ---------------------------------------------------------------------------------------------
# keypoints


def test_keypoint_matrix_docstring_example():
    K = keypoint_matrix([0, [1, 2]], 3)
    torch.testing.assert_close(K, torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.5, 0.5]]))


def test_keypoint_matrix_averages(generator, dtype, device):
    verts = torch.randn(10, 3, generator=generator, dtype=dtype).to(device)
    spec = [3, [1, 4, 7], [9], [2, 2, 5]]
    K = keypoint_matrix(spec, 10, dtype=dtype, device=device)
    assert K.shape == (4, 10) and K.dtype == dtype and K.device == device
    assert (K >= 0).all()
    torch.testing.assert_close(K.sum(1), torch.ones(4, dtype=dtype, device=device))
    expected = torch.stack([verts[3], verts[[1, 4, 7]].mean(0), verts[9], verts[[2, 2, 5]].mean(0)])
    torch.testing.assert_close(K @ verts, expected)
    # a repeated index counts twice
    assert float(K[3, 2]) == pytest.approx(2 / 3) and float(K[3, 5]) == pytest.approx(1 / 3)


@pytest.mark.parametrize(
    ("spec", "pattern"),
    [
        ([0, 5], r"keypoint 1 has index 5, expected an int in \[0, 5\)"),
        ([0, -1], r"keypoint 1 has index -1, expected an int in \[0, 5\)"),
        ([[0, 1], [2, 7]], r"keypoint 1 has index 7"),
        ([[0, 1.5]], r"keypoint 0 has index 1.5"),
        ([0, []], r"vertex_indices: keypoint 1 lists no vertex"),
        ([[], 0], r"vertex_indices: keypoint 0 lists no vertex"),
    ],
)
def test_keypoint_matrix_errors(spec, pattern):
    with pytest.raises(ValueError, match=pattern):
        keypoint_matrix(spec, 5)


def test_load_keypoints_bird(shared_data, bird):
    names, indices = load_keypoints(shared_data / "templates" / "bird_keypoints.json")
    assert names == CUB_PART_NAMES
    assert len(indices) == 15 and all(isinstance(i, int) and 0 <= i < BIRD_N for i in indices)
    assert indices[:2] == [84, 550]
    # CUB part order (cub/parts.txt), side-independent names checked word by word
    parts_file = shared_data / "cub" / "parts.txt"
    if parts_file.is_file():
        cub = [line.split(" ", 1)[1].strip() for line in parts_file.read_text().splitlines()]
        for ours, theirs in zip(names, cub, strict=True):
            word = {"FHead": "forehead"}.get(ours, ours)
            if ours[0] in "LR" and ours[1].isupper():
                word = ours[1:]
            assert word.lower() in theirs.lower(), (ours, theirs)
    verts = bird[0]
    K = keypoint_matrix(indices, BIRD_N, dtype=torch.float64)
    kp = K @ verts
    torch.testing.assert_close(kp, verts[indices])
    # README: entries 7-9 (1-based, the R* names) sit at +x, the L* ones at -x
    assert (kp[6:9, 0] > 0).all() and (kp[10:13, 0] < 0).all()


def test_load_keypoints_lists_and_errors(tmp_path):
    path = tmp_path / "kp.json"
    path.write_text(json.dumps({"a": 1, "b": [2, 3]}))
    names, indices = load_keypoints(path)
    assert names == ["a", "b"] and indices == [1, [2, 3]]
    torch.testing.assert_close(
        keypoint_matrix(indices, 4), torch.tensor([[0.0, 1, 0, 0], [0, 0, 0.5, 0.5]])
    )
    bad = tmp_path / "list.json"
    bad.write_text("[1, 2, 3]")
    with pytest.raises(ValueError, match="expected a JSON object of name -> vertex index"):
        load_keypoints(bad)
    with pytest.raises(FileNotFoundError):
        load_keypoints(Path(tmp_path) / "missing.json")


def test_is_closed() -> None:
    import trimesh

    from ttp.geometry import is_closed

    sphere = trimesh.creation.icosphere(subdivisions=2)
    faces = torch.as_tensor(sphere.faces)
    assert is_closed(faces)
    assert not is_closed(faces[1:])  # a hole
    assert not is_closed(torch.cat((faces[:1].flip(1), faces[1:])))  # one face turned over
    assert not is_closed(torch.cat((faces, faces[:1])))  # a duplicated face
    assert not is_closed(torch.zeros(0, 3, dtype=torch.int64))
    with pytest.raises(TypeError, match="faces"):
        is_closed(faces.float())


def test_is_closed_on_templates(shared_data) -> None:
    """Against trimesh's watertight and winding checks, on the real templates and on each with
    a face removed."""
    import trimesh

    from ttp.geometry import is_closed, load_mesh

    for name in ("bird", "horse", "cow", "spot"):
        verts, faces = load_mesh(shared_data / "templates" / f"{name}.obj")
        for f in (faces, faces[1:]):
            mesh = trimesh.Trimesh(verts.numpy(), f.numpy(), process=False)
            assert is_closed(f) == (mesh.is_watertight and mesh.is_winding_consistent), name


def test_load_mesh_names_a_corrupt_file(tmp_path):
    path = tmp_path / "bad.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nf 1 2 x\n")
    with pytest.raises(ValueError, match=r"bad\.obj"):
        load_mesh(path)


def test_split_faces_checks_its_arguments():
    from ttp.geometry.mesh import split_faces

    with pytest.raises(ShapeError, match="midpoints"):
        split_faces(torch.tensor([[0, 1, 2]]), torch.tensor([[3, 4]]))
    with pytest.raises(TypeError, match="faces"):
        split_faces(torch.tensor([[0.0, 1, 2]]), torch.tensor([[3, 4, 5]]))


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_save_points_reads_back_with_trimesh(tmp_path, suffix):
    """A point cloud written by ``save_points`` is read back by trimesh (the reference reader)
    with the same points in the same order."""
    g = torch.Generator().manual_seed(0)
    points = torch.randn(7, 3, generator=g, dtype=torch.float64)
    path = tmp_path / f"cloud{suffix}"
    save_points(path, points)
    loaded = trimesh.load(path, process=False)
    np.testing.assert_allclose(np.asarray(loaded.vertices), points.numpy(), rtol=1e-8)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary left


def test_save_points_errors(tmp_path):
    with pytest.raises(ValueError, match=r"\.ply or \.obj"):
        save_points(tmp_path / "cloud.stl", torch.zeros(3, 3))
    with pytest.raises(ShapeError, match="points"):
        save_points(tmp_path / "cloud.ply", torch.zeros(3, 2))
