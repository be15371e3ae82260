r"""Lambertian shading: the one shading rule of the library, for the synthetic data's colours
and for grey preview renders of meshes (figures)."""

from __future__ import annotations

import math

import torch

from ttp.geometry import WeakPerspectiveCamera, check_tensor, vertex_normals

from .interpolate import interpolate
from .rasterize import rasterize

__all__ = ["lambertian", "render_shaded"]


def lambertian(
    normals: torch.Tensor, light: torch.Tensor, ambient: float | torch.Tensor
) -> torch.Tensor:
    r"""Lambertian intensity :math:`a + (1 - a) \max(0, n \cdot l)` of unit normals.

    Args:
        normals: (B, N, 3) unit normals, in the frame of ``light``.
        light: (B, 3) or (3,) unit vectors pointing from the surface towards the light.
        ambient: :math:`a`, a number or (B, 1) per batch element, in [0, 1].

    Returns:
        (B, N) intensities in [a, 1].

    Example:
        >>> normals = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
        >>> lambertian(normals, torch.tensor([0.0, 0.0, 1.0]), 0.25)
        tensor([[1.0000, 0.2500]])
    """
    check_tensor(normals, "normals", ("B", "N", 3))
    if isinstance(light, torch.Tensor) and light.dim() == 1:
        check_tensor(light, "light", (3,))
        light = light.expand(normals.shape[0], 3)
    check_tensor(light, "light", (normals.shape[0], 3))
    diffuse = (normals * light[:, None]).sum(-1).clamp(min=0)
    return ambient + (1 - ambient) * diffuse


#: the preview light: from the upper right, in front of the object (camera frame: x right, y
#: down, the camera at -z)
_PREVIEW_LIGHT = (0.3 / math.sqrt(0.98), -0.5 / math.sqrt(0.98), -0.8 / math.sqrt(0.98))


def render_shaded(
    verts: torch.Tensor,
    faces: torch.Tensor,
    camera: WeakPerspectiveCamera,
    image_size: int | tuple[int, int],
    *,
    ambient: float = 0.25,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A grey Lambertian render of meshes seen by a camera, for figures.

    The vertex normals (:func:`~ttp.geometry.vertex_normals`) are rotated into the camera
    frame, shaded by :func:`lambertian` under a fixed light from the upper right in front of the
    object, and interpolated over the z-buffer's nearest faces.

    Args:
        verts: (B, N, 3) vertices, object frame.
        faces: (F, 3) int64 faces, counter-clockwise seen from outside.
        camera: a batch of B weak-perspective cameras.
        image_size: ``S`` or ``(H, W)``.
        ambient: the ambient level.

    Returns:
        ``(grey (B, H, W) in [ambient, 1], mask (B, H, W) bool)``; grey is 0 off the mesh.

    Example:
        >>> import trimesh
        >>> sphere = trimesh.creation.icosphere(subdivisions=2)
        >>> verts = torch.as_tensor(sphere.vertices, dtype=torch.float32)[None]
        >>> camera = WeakPerspectiveCamera(torch.eye(3)[None], torch.zeros(1, 2), 0.5)
        >>> grey, mask = render_shaded(verts, torch.as_tensor(sphere.faces), camera, 32)
        >>> grey.shape, bool(mask[0, 16, 16]), bool(mask[0, 0, 0])
        (torch.Size([1, 32, 32]), True, False)
    """
    check_tensor(verts, "verts", ("B", "N", 3))
    ndc = camera.transform_points(verts)
    fragments = rasterize(ndc, faces, image_size)
    normals = vertex_normals(verts, faces) @ camera.rotation.transpose(-1, -2)
    light = verts.new_tensor(_PREVIEW_LIGHT)
    shade = lambertian(normals, light, ambient)[..., None]
    grey = interpolate(fragments, faces, shade)[..., 0, 0]
    return grey, fragments.foreground
