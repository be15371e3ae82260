"""Input builders for the loss tests and benchmarks (PyTorch3D style).

Everything is deterministic given a seeded ``torch.Generator``; tensors are built in float64
and cast at the end.

- :func:`ellipse_masks`: (B, H, W) binary masks of random ellipses.
- :func:`random_points2d`: (B, N, 2) image points, NDC.
- :func:`icosphere_mesh`, :func:`template_mesh`: small and real templates.
- :func:`smooth_deformation`: a random smooth non-rigid deformation (twist, bend, ripples).
- :func:`tiny_feature_network`: a small random convolutional feature network.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import torch

from ttp.geometry import load_mesh, random_rotation


def ellipse_masks(
    batch: int,
    height: int,
    width: int,
    *,
    generator: torch.Generator,
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """(B, H, W) masks of rotated ellipses, semi-axes 0.2-0.6 NDC, centres within 0.3 NDC."""
    centre = 0.6 * torch.rand(batch, 1, 1, 2, generator=generator, dtype=torch.float64) - 0.3
    axes = 0.2 + 0.4 * torch.rand(batch, 1, 1, 2, generator=generator, dtype=torch.float64)
    angle = math.pi * torch.rand(batch, 1, 1, generator=generator, dtype=torch.float64)
    ys = (2 * torch.arange(height, dtype=torch.float64) + 1) / height - 1
    xs = (2 * torch.arange(width, dtype=torch.float64) + 1) / width - 1
    grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1)[None]  # (1, H, W, 2)
    d = grid - centre
    c, s = torch.cos(angle), torch.sin(angle)
    a = (c * d[..., 0] + s * d[..., 1]) / axes[..., 0]
    b = (-s * d[..., 0] + c * d[..., 1]) / axes[..., 1]
    return ((a * a + b * b) <= 1).to(dtype)


def random_points2d(
    batch: int,
    num_points: int,
    *,
    generator: torch.Generator,
    spread: float = 0.6,
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """(B, N, 2) points uniform in [-spread, spread]^2, NDC."""
    u = torch.rand(batch, num_points, 2, generator=generator, dtype=torch.float64)
    return (spread * (2 * u - 1)).to(dtype)


@functools.lru_cache(maxsize=4)
def _icosphere(subdivisions: int) -> tuple[torch.Tensor, torch.Tensor]:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    verts = torch.as_tensor(mesh.vertices, dtype=torch.float64)
    return verts, torch.as_tensor(mesh.faces, dtype=torch.int64)


def icosphere_mesh(
    subdivisions: int = 1, *, stretch: tuple[float, float, float] = (0.6, 1.2, 0.7), dtype=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """A stretched trimesh icosphere: (verts (N, 3), faces (F, 3)); N = 42 / 162 / 642 for
    1 / 2 / 3 subdivisions. The stretch makes its cotangent weights irregular."""
    verts, faces = _icosphere(subdivisions)
    verts = verts * torch.tensor(stretch, dtype=torch.float64)
    return verts.to(dtype or torch.float64), faces.clone()


def template_mesh(
    name: str, shared_data: Path, *, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor]:
    """``templates/<name>.obj`` of the shared data (``bird``, ``spot``, ...)."""
    return load_mesh(shared_data / "templates" / f"{name}.obj", dtype=dtype)


def smooth_deformation(
    verts: torch.Tensor,
    batch: int,
    *,
    generator: torch.Generator,
    amplitude: float = 0.15,
    twist: float = 0.6,
    rigid: bool = True,
) -> torch.Tensor:
    """(B, N, 3) smooth non-rigid deformations of ``verts`` (N, 3).

    A twist about z by up to ``twist`` radians per unit of z, a bend, and ripples
    ``amplitude * size * sin(2 pi X F / size + phase)`` with ``F ~ N(0, I)``; then, if ``rigid``,
    a random rotation and translation, so the best local rotations are far from the identity.
    """
    X = verts.detach().to(torch.float64)
    size = (X - X.mean(0)).norm(dim=-1).max()
    out = []
    for _ in range(batch):
        k = twist * (2 * torch.rand((), generator=generator, dtype=torch.float64) - 1) / size
        angle = k * X[:, 2]
        c, s = torch.cos(angle), torch.sin(angle)
        Y = torch.stack((c * X[:, 0] - s * X[:, 1], s * X[:, 0] + c * X[:, 1], X[:, 2]), -1)
        bend = 0.3 * torch.randn(3, generator=generator, dtype=torch.float64) / size
        Y = Y + bend * (X[:, :1] ** 2)
        F = torch.randn(3, 3, generator=generator, dtype=torch.float64)
        phase = 2 * math.pi * torch.rand(3, generator=generator, dtype=torch.float64)
        Y = Y + amplitude * size * torch.sin(2 * math.pi * X @ F / size + phase)
        if rigid:
            R = random_rotation(generator=generator, dtype=torch.float64)
            t = torch.randn(3, generator=generator, dtype=torch.float64)
            Y = Y @ R.T + t
        out.append(Y)
    if not out:
        return X.new_zeros(0, *X.shape).to(verts.dtype)
    return torch.stack(out).to(verts.dtype)


def tiny_feature_network(
    in_channels: int = 3, *, generator: torch.Generator, dtype: torch.dtype = torch.float64
) -> torch.nn.Module:
    """A random two-stage conv net returning ``[relu(conv1(x)), relu(conv2(pool(...)))]``
    (8 and 16 channels), in eval mode."""

    class Net(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.conv1 = torch.nn.Conv2d(in_channels, 8, 3, padding=1)
            self.conv2 = torch.nn.Conv2d(8, 16, 3, padding=1)

        def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
            f1 = torch.relu(self.conv1(x))
            f2 = torch.relu(self.conv2(torch.nn.functional.avg_pool2d(f1, 2)))
            return [f1, f2]

    net = Net().to(dtype)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(0.5 * torch.randn(p.shape, generator=generator, dtype=torch.float64))
    return net.eval()


def chamfer_problem(
    batch: int,
    size: int,
    num_points: int,
    *,
    generator: torch.Generator,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(points (B, N, 2), masks (B, size, size)): ellipse masks and points around them."""
    masks = ellipse_masks(batch, size, size, generator=generator, dtype=dtype)
    points = random_points2d(batch, num_points, generator=generator, spread=0.8, dtype=dtype)
    return points, masks
