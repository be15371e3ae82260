"""Input builders shared by the tests and the benchmarks (PyTorch3D style)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import torch

from ttp.geometry import random_rotation, so3_exp


def shared_data_dir() -> Path:
    """../shared/data beside the repository, or TTP_SHARED_DATA."""
    root = Path(__file__).resolve().parents[1]
    return Path(os.environ.get("TTP_SHARED_DATA", root.parent / "shared" / "data"))


#: angles where SO(3) maps are singular or switch branch (the threshold ones are added per dtype)
HARD_ANGLES = (0.0, 1e-8, 1e-4, 0.5, math.pi / 2, math.pi - 1e-6, math.pi)


def random_axis_angles(
    n: int,
    *,
    max_angle: float = math.pi,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """(n, 3) axis-angle vectors with uniformly random axes and angles in [0, max_angle)."""
    axis = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = torch.rand(n, 1, generator=generator, dtype=torch.float64) * max_angle
    return (axis * angle).to(dtype)


def axis_angles_at(
    angles, *, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """(len(angles), 3) axis-angle vectors with random axes and the given angles."""
    angles = torch.as_tensor(angles, dtype=torch.float64)
    axis = torch.randn(angles.shape[0], 3, generator=generator, dtype=torch.float64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    return (axis * angles[:, None]).to(dtype)


def random_rotations(
    n: int, *, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """(n, 3, 3) uniformly random rotations."""
    return random_rotation(n, generator=generator, dtype=dtype)


def rotations_at(
    angles, *, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """(len(angles), 3, 3) rotations by the given angles about random axes."""
    return so3_exp(axis_angles_at(angles, generator=generator, dtype=torch.float64)).to(dtype)


def template_mesh(dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor, str]:
    """``(verts (642, 3), faces (1280, 3), name)``: the bird template when the shared data is
    present, otherwise an icosphere of the same size; normalised (zero mean, unit RMS radius)."""
    import trimesh

    from ttp.geometry import load_mesh, normalize_verts

    path = shared_data_dir() / "templates" / "bird.obj"
    if path.is_file():
        verts, faces = load_mesh(path, dtype=dtype)
        name = "bird"
    else:
        sphere = trimesh.creation.icosphere(subdivisions=3)
        verts = torch.as_tensor(sphere.vertices, dtype=dtype)
        faces = torch.as_tensor(sphere.faces, dtype=torch.int64)
        name = "icosphere"
    return normalize_verts(verts), faces, name


def projected_meshes(
    verts: torch.Tensor,
    batch: int,
    *,
    scale: float = 0.45,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """``(batch, N, 3)`` NDC copies of ``verts (N, 3)`` under random rotations, at ``scale``
    and a small random offset, as the rasteriser takes them (x, y and depth)."""
    from ttp.geometry import WeakPerspectiveCamera

    rotation = random_rotation(batch, generator=generator, dtype=verts.dtype)
    offset = 0.1 * torch.randn(batch, 2, generator=generator, dtype=torch.float64)
    camera = WeakPerspectiveCamera(
        rotation, offset.to(verts.dtype), torch.full((batch,), scale, dtype=verts.dtype)
    )
    points = verts.expand(batch, -1, -1)
    return torch.cat((camera.project(points), camera.depth(points)[..., None]), dim=-1)
