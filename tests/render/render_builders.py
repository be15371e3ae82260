"""Input builders of the render tests: triangle soups, procedural closed meshes, cameras."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from ttp.geometry import WeakPerspectiveCamera, load_mesh, normalize_verts, random_rotation


def triangle_soup(
    batch: int,
    num_faces: int,
    *,
    generator: torch.Generator,
    dtype: torch.dtype = torch.float64,
    spread: float = 1.2,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, 3F, 3)`` independent random triangles (xy in [-spread, spread], z in [0, 1]):
    they overlap, interpenetrate, face both ways and poke out of the image."""
    xy = (2 * torch.rand(batch, 3 * num_faces, 2, generator=generator, dtype=dtype) - 1) * spread
    z = torch.rand(batch, 3 * num_faces, 1, generator=generator, dtype=dtype)
    faces = torch.arange(3 * num_faces).reshape(num_faces, 3)
    return torch.cat((xy, z), -1), faces


def special_faces(dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """``(15, 3)`` verts and ``(5, 3)`` faces of the awkward cases, one face each:

    0. edge-on: collinear in xy (zero screen area) but not in 3D;
    1. collapsed: two coincident corners;
    2. fully outside the image;
    3. partly outside: a corner far beyond the right edge;
    4. covering the whole image (and far beyond it), behind everything else (z = 2).
    """
    verts = torch.tensor(
        [
            [-0.8, -0.8, 0.1], [0.0, 0.0, 0.5], [0.8, 0.8, 0.9],  # edge-on
            [0.3, -0.2, 0.2], [0.3, -0.2, 0.2], [-0.4, 0.6, 0.3],  # collapsed
            [1.5, 1.5, 0.0], [2.5, 1.5, 0.0], [1.5, 2.5, 0.0],  # outside
            [0.2, -0.3, 0.4], [4.0, 0.1, 0.6], [0.1, 0.5, 0.2],  # partly outside
            [-9.0, -9.0, 2.0], [-9.0, 19.0, 2.0], [19.0, -9.0, 2.0],  # whole image
        ],
        dtype=dtype,
    )  # fmt: skip
    return verts, torch.arange(15).reshape(5, 3)


def jittered_grid(
    rows: int, cols: int, *, generator: torch.Generator, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(1, rows * cols, 3)`` a wavy, jittered height field over [-0.9, 0.9]^2 with shared
    edges, and its ``(2 (rows - 1) (cols - 1), 3)`` faces (consistently oriented)."""
    ys, xs = torch.meshgrid(
        torch.linspace(-0.9, 0.9, rows, dtype=dtype),
        torch.linspace(-0.9, 0.9, cols, dtype=dtype),
        indexing="ij",
    )
    jitter = 0.3 * (torch.rand(2, rows, cols, generator=generator, dtype=dtype) - 0.5)
    x, y = xs + jitter[0] * 1.8 / cols, ys + jitter[1] * 1.8 / rows
    z = 0.5 + 0.3 * torch.sin(3 * x) * torch.cos(2 * y)
    verts = torch.stack((x, y, z), -1).reshape(1, -1, 3)
    idx = torch.arange(rows * cols).reshape(rows, cols)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = torch.cat((torch.stack((a, c, b), -1), torch.stack((b, c, d), -1))).reshape(-1, 3)
    return verts, faces


def _tensors(mesh: trimesh.Trimesh, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    verts = torch.as_tensor(np.asarray(mesh.vertices), dtype=dtype)
    return verts, torch.as_tensor(np.asarray(mesh.faces), dtype=torch.int64)


def sphere(
    subdivisions: int = 2, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor]:
    """A unit icosphere, outward faces (162 verts / 320 faces at 2 subdivisions)."""
    return _tensors(trimesh.creation.icosphere(subdivisions=subdivisions), dtype)


def torus(dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """A torus (radii 1 and 0.4, 288 verts / 576 faces), outward faces: it hides itself."""
    return _tensors(trimesh.creation.torus(1.0, 0.4, major_sections=24, minor_sections=12), dtype)


def two_spheres(dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """Two interpenetrating icospheres (radii 1 and 0.7, centres 1.1 apart) as one soup."""
    a = trimesh.creation.icosphere(subdivisions=2)
    b = trimesh.creation.icosphere(subdivisions=2, radius=0.7)
    b.apply_translation([1.1, 0.2, -0.1])
    verts = np.concatenate((a.vertices, b.vertices))
    faces = np.concatenate((a.faces, b.faces + len(a.vertices)))
    return torch.as_tensor(verts, dtype=dtype), torch.as_tensor(faces, dtype=torch.int64)


def bird(shared_data, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """The bird template (642 verts / 1280 faces), normalised (zero mean, unit RMS radius)."""
    verts, faces = load_mesh(shared_data / "templates" / "bird.obj", dtype=dtype)
    return normalize_verts(verts), faces


def fitting_cameras(
    verts: torch.Tensor, batch: int, *, generator: torch.Generator, fill: float = 0.9
) -> WeakPerspectiveCamera:
    """B cameras with random rotations, no translation, and the scale that puts the mesh's
    bounding sphere (about the origin) at radius ``fill`` in NDC."""
    dtype = verts.dtype
    rotation = random_rotation(batch, generator=generator, dtype=dtype)
    scale = torch.full((batch,), fill / float(verts.norm(dim=-1).max()), dtype=dtype)
    return WeakPerspectiveCamera(rotation, torch.zeros(batch, 2, dtype=dtype), scale)


def projected(
    verts: torch.Tensor, batch: int, *, generator: torch.Generator, fill: float = 0.9
) -> tuple[torch.Tensor, WeakPerspectiveCamera]:
    """``(B, N, 3)`` NDC vertices of ``verts (N, 3)`` under :func:`fitting_cameras`."""
    camera = fitting_cameras(verts, batch, generator=generator, fill=fill)
    return camera.transform_points(verts.expand(batch, -1, -1)), camera


def mirror_permutation(verts: torch.Tensor) -> torch.Tensor:
    """``(N,)`` the permutation ``p`` with ``verts[p] ~ verts * (-1, 1, 1)``, by nearest match."""
    flipped = verts * verts.new_tensor([-1.0, 1.0, 1.0])
    perm = torch.cdist(flipped, verts).argmin(dim=1)
    if not torch.equal(perm[perm], torch.arange(len(verts))):
        raise ValueError("the mesh is not mirror-symmetric about x = 0")
    return perm


def symmetrize(verts: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    """Vertices exactly mirror-symmetric under ``perm``: ``out[perm] == out * (-1, 1, 1)``.

    ``(v + P v[perm]) / 2`` is symmetric bit for bit, since float addition commutes.
    """
    flip = verts.new_tensor([-1.0, 1.0, 1.0])
    return (verts + verts[perm] * flip) / 2
