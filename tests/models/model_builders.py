"""Tiny inputs for the reconstructor, trainer and evaluation tests (fast on one core).

- :func:`tiny_mesh`: a 42-vertex stretched icosphere, normalised, with its 80 faces.
- :func:`tiny_model`: TTP or the CMR baseline on it with a width-4 encoder.
- :class:`TinyDataset` / :func:`tiny_dataset`: rendered views of the mesh with the sample keys
  of ``ttp.data`` (image, mask, keypoints, visibility, bbox, ground-truth rotation and
  vertices), deterministic per seed.
"""

from __future__ import annotations

import torch

from ttp.geometry import WeakPerspectiveCamera, normalize_verts, random_rotation
from ttp.models.cmr import CMRBaseline
from ttp.models.encoder import ResNet18Encoder
from ttp.models.ttp_model import TTP
from ttp.render import interpolate, rasterize

#: the tiny mesh's keypoint vertices
KEYPOINT_VERTICES = (0, 5, 11, 20, 33)


def tiny_mesh(dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """``(verts (42, 3), faces (80, 3))``: an icosphere stretched to three distinct axes."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=1)
    verts = torch.as_tensor(sphere.vertices, dtype=torch.float64)
    verts = normalize_verts(verts * torch.tensor([0.6, 1.2, 0.7], dtype=torch.float64))
    return verts.to(dtype), torch.as_tensor(sphere.faces, dtype=torch.int64)


def keypoint_matrix(num_verts: int = 42, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(P, N) selecting :data:`KEYPOINT_VERTICES`."""
    matrix = torch.zeros(len(KEYPOINT_VERTICES), num_verts, dtype=dtype)
    matrix[torch.arange(len(KEYPOINT_VERTICES)), torch.tensor(KEYPOINT_VERTICES)] = 1.0
    return matrix


def tiny_model(
    kind: str = "ttp", *, num_basis: int = 2, dtype: torch.dtype = torch.float32, seed: int = 0
) -> TTP | CMRBaseline:
    """A TTP (``kind="ttp"``) or CMR baseline (``"cmr"``) on :func:`tiny_mesh`, width-4 encoder."""
    verts, faces = tiny_mesh(dtype)
    torch.manual_seed(seed)
    encoder = ResNet18Encoder(out_channels=16, width=4, output_size=2)
    if kind == "ttp":
        return TTP(verts, faces, num_basis=num_basis, encoder=encoder)
    return CMRBaseline(verts, faces, encoder=encoder, hidden=16)


class TinyDataset:
    """Stacked samples with ``__getitem__`` (a dict per sample) and ``batch(indices)``."""

    def __init__(self, data: dict[str, torch.Tensor]) -> None:
        self.data = data
        self.size = next(iter(data.values())).shape[0]

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {k: v[index] for k, v in self.data.items()}

    def batch(self, indices: list[int]) -> dict[str, torch.Tensor]:
        idx = torch.as_tensor(indices, dtype=torch.int64)
        return {k: v[idx] for k, v in self.data.items()}


def tiny_dataset(size: int = 8, image_size: int = 16, seed: int = 0) -> TinyDataset:
    """Views of :func:`tiny_mesh` (slightly deformed), coloured by vertex position."""
    g = torch.Generator().manual_seed(seed)
    verts, faces = tiny_mesh(torch.float32)
    rotation = random_rotation(size, generator=g)
    translation = 0.1 * (2 * torch.rand(size, 2, generator=g) - 1)
    scale = 0.4 + 0.1 * torch.rand(size, generator=g)
    camera = WeakPerspectiveCamera(rotation, translation, scale)
    shapes = verts + 0.05 * torch.randn(size, *verts.shape, generator=g)
    ndc = camera.transform_points(shapes)
    fragments = rasterize(ndc, faces, image_size)
    mask = fragments.foreground.float()
    colours = (shapes - shapes.amin(1, keepdim=True)) / (
        shapes.amax(1, keepdim=True) - shapes.amin(1, keepdim=True)
    )
    image = interpolate(fragments, faces, colours)[..., 0, :].permute(0, 3, 1, 2)
    image = image + 0.2 * (1 - mask[:, None])
    keypoints = ndc[:, list(KEYPOINT_VERTICES), :2]
    xy = ndc[..., :2]
    bbox = torch.cat((xy.amin(1), xy.amax(1)), -1)
    return TinyDataset(
        {
            "image": image.clamp(0, 1),
            "mask": mask,
            "keypoints": keypoints,
            "keypoint_visibility": torch.ones(size, len(KEYPOINT_VERTICES), dtype=torch.bool),
            "bbox": bbox,
            "rotation": rotation,
            "translation": translation,
            "scale": scale,
            "vertices": shapes,
            "index": torch.arange(size),
        }
    )
