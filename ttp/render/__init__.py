"""A differentiable rasteriser in pure PyTorch (imports only ``ttp.geometry``).

Meshes arrive already projected to NDC (``x`` right, ``y`` down, ``z`` depth, nearer is smaller;
:meth:`WeakPerspectiveCamera.transform_points <ttp.geometry.WeakPerspectiveCamera.transform_points>`
does it for a weak-perspective camera). A batch of meshes shares one ``faces (F, 3)``; meshes
with different face sets are rendered one call each. :func:`rasterize` gives the
z-buffer fragments, :func:`interpolate` carries per-vertex attributes to pixels,
:func:`soft_silhouette` is the differentiable mask, :func:`vertex_visibility` tests the depth
at each vertex (and :func:`visible_vertices` reads the z-buffer at pixel centres),
:func:`render_texture` / :func:`render_mirrored_texture` texture a mesh from the input image at
its regressed 2D points, and :func:`render_shaded` is a grey Lambertian preview
(:func:`lambertian`, the shading rule the synthetic data use too).

Example:
    >>> import torch
    >>> from ttp.render import rasterize, soft_silhouette
    >>> verts = torch.tensor([[[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, 0.5, 0.0]]])
    >>> faces = torch.tensor([[0, 1, 2]])
    >>> rasterize(verts, faces, image_size=16).foreground.sum().item()
    36
    >>> soft_silhouette(verts, faces, image_size=16).shape
    torch.Size([1, 16, 16])
"""

from .interpolate import interpolate
from .rasterize import Fragments, rasterize
from .shading import lambertian, render_shaded
from .silhouette import soft_silhouette
from .texture import TexturedRender, render_mirrored_texture, render_texture
from .visibility import vertex_visibility, visible_vertices

__all__ = [
    "Fragments",
    "TexturedRender",
    "interpolate",
    "lambertian",
    "rasterize",
    "render_mirrored_texture",
    "render_shaded",
    "render_texture",
    "soft_silhouette",
    "vertex_visibility",
    "visible_vertices",
]
