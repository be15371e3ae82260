r"""The procedural bird: the embedded default category, which needs no data."""

from __future__ import annotations

import torch

from ttp.geometry import keypoint_matrix, normalize_verts
from ttp.geometry.mesh import split_faces

from .bends import BoundingFrame, smootherstep
from .cub import CUB_KEYPOINT_FLIP, CUB_KEYPOINT_NAMES
from .symmetry import mirror_permutation
from .template import CategoryTemplate, assemble_template

__all__ = ["bird_template"]


_ICOSAHEDRON_FACES = (
    (0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
    (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9),
    (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1),
)  # fmt: skip


def _icosphere(subdivisions: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The unit icosphere (float64, outward faces): an icosahedron whose faces are split in four
    ``subdivisions`` times, new vertices at edge midpoints pushed to the sphere. Its vertex set
    is exactly symmetric under ``x -> -x`` (the midpoint and the norm are computed on mirrored
    inputs with mirrored results, bit for bit)."""
    t = (1 + 5**0.5) / 2
    verts = torch.tensor(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
        dtype=torch.float64,
    )  # fmt: skip
    verts = verts / verts.norm(dim=1, keepdim=True)
    faces = torch.tensor(_ICOSAHEDRON_FACES, dtype=torch.int64)
    for _ in range(subdivisions):
        directed = torch.stack((faces, faces.roll(-1, dims=1)), -1).reshape(-1, 2)
        edges, inverse = torch.unique(directed.sort(1).values, dim=0, return_inverse=True)
        mid = verts[edges].sum(1) / 2
        mid = mid / mid.norm(dim=1, keepdim=True)
        faces = split_faces(faces, len(verts) + inverse.reshape(-1, 3))
        verts = torch.cat((verts, mid))
    return verts, faces


def _bird_shape(p: torch.Tensor) -> torch.Tensor:
    """Unit-sphere points (N, 3) to the bird surface, by smooth mirror-symmetric displacements.

    Every displacement depends on ``|x|`` (and ``x`` through ``sign(x)`` for its x component),
    so ``x -> -x`` symmetry of the sphere is kept exactly.
    """
    px, py, pz = p.unbind(-1)
    ax, sx = px.abs(), torch.where(px >= 0, 1.0, -1.0).to(p)
    # body: an egg, plumper at the breast
    x = 0.42 * ax * (1 - 0.12 * py)
    y = 0.85 * py
    z = 0.52 * pz * (1 - 0.12 * py)
    # wings: the side caps pulled out, thinned to a narrow chord, flattened onto the back
    w = smootherstep(ax, 0.66, 0.98)
    x = x + 0.85 * w
    y = y * (1 - 0.6 * w) + 0.28 * w * w
    z = z * (1 - 0.9 * w) + 0.25 * w
    # neck and head: the front cap narrowed, then raised and rounded
    n = smootherstep(-py, 0.45, 0.7)
    x = x * (1 - 0.3 * n)
    z = z * (1 - 0.3 * n)
    h = smootherstep(-py, 0.62, 0.9)
    y = y - 0.15 * h
    z = z + 0.42 * h
    x = x * (1 + 0.35 * h)
    z = z * (1 + 0.35 * h) - 0.0 * h
    # beak: the front tip drawn out to a point
    b = smootherstep(-py, 0.92, 1.0)
    y = y - 0.45 * b
    x = x * (1 - 0.8 * b)
    z = (z - 0.42) * (1 - 0.8 * b) + 0.42 - 0.04 * b
    # tail: the back cap drawn out, flattened and fanned
    t = smootherstep(py, 0.6, 0.95)
    y = y + 0.75 * t
    z = z * (1 - 0.85 * t) + 0.1 * t
    x = x * (1 + 0.5 * t)
    return torch.stack((sx * x, y, z), -1)


def bird_template(subdivisions: int = 3, *, dtype: torch.dtype = torch.float32) -> CategoryTemplate:
    """The procedural bird: the embedded default category, which needs no data.

    An icosphere (``subdivisions=3``: 642 vertices, 1280 faces) is deformed by smooth
    displacement fields into a body, a raised head with a pointed beak, two swept wings and a
    flat tail, in the canonical frame (beak at ``-y``, up ``+z``, the bird's left at ``+x``). The
    icosphere is exactly symmetric under :math:`x \\mapsto -x` and every displacement keeps that,
    so ``mirror_index`` is an exact involution. The mesh stays genus 0,
    watertight, with outward (counter-clockwise) faces, and is normalised (zero mean, unit RMS
    radius). Its 15 keypoints are vertices named as the CUB parts (``CUB_KEYPOINT_NAMES``,
    legs on the underside), with ``CUB_KEYPOINT_FLIP``; its modes are :func:`bend_modes`.

    Args:
        subdivisions: icosphere subdivisions, 1 to 5 (162, 642, 2562, ... vertices).
        dtype: the floating dtype of the tensors.

    Returns:
        The template.

    Raises:
        ValueError: ``subdivisions`` out of range.

    Example:
        >>> template = bird_template()
        >>> mirrored = template.mirror(template.verts)
        >>> bool((mirrored - template.verts).abs().max() < 1e-6)
        True
    """
    if isinstance(subdivisions, bool) or not isinstance(subdivisions, int):
        raise TypeError(f"subdivisions: expected an int, got {subdivisions!r}")
    if not 1 <= subdivisions <= 5:
        raise ValueError(f"subdivisions: expected 1 to 5, got {subdivisions}")
    sphere, faces = _icosphere(subdivisions)
    mirror_index = mirror_permutation(sphere)
    verts = _bird_shape(sphere)
    verts = normalize_verts(verts)
    # exact symmetry (normalisation may leave x-mean rounding): average with the mirror image
    flip = verts.new_tensor((-1.0, 1.0, 1.0))
    verts = 0.5 * (verts + verts[mirror_index] * flip)
    keypoint_index = _bird_keypoints(verts, mirror_index)
    names = CUB_KEYPOINT_NAMES
    return assemble_template(
        verts.to(dtype),
        faces,
        mirror_index,
        names,
        keypoint_matrix(keypoint_index, verts.shape[0], dtype=dtype),
        torch.tensor(CUB_KEYPOINT_FLIP),
        name="bird",
    )


def _bird_keypoints(verts: torch.Tensor, mirror_index: torch.Tensor) -> list[int]:
    """Vertex index of each CUB part on the procedural bird (left parts at +x)."""
    f = BoundingFrame(verts)
    x, y, z = verts.unbind(-1)
    plane = mirror_index == torch.arange(verts.shape[0])  # vertices on x = 0
    big = torch.finfo(verts.dtype).max

    def best(score: torch.Tensor, where: torch.Tensor) -> int:
        return int(torch.where(where, score, -big).argmax())

    head = f.along < 0.3
    body = (f.along > 0.3) & (f.along < 0.7) & (f.side < 0.45)
    ys = {k: f.y_at(v) for k, v in {"eye": 0.17, "forehead": 0.09, "crown": 0.2,
                                    "nape": 0.3, "throat": 0.2, "breast": 0.32,
                                    "belly": 0.5, "back": 0.52, "leg": 0.55}.items()}  # fmt: skip

    def near(key: str) -> torch.Tensor:
        return -(y - ys[key]).abs()

    index = {
        "beak": best(-y, plane),
        "tail": best(y, plane),
        "crown": best(z + near("crown"), plane & head),
        "forehead": best(z + 4 * near("forehead"), plane & head),
        "nape": best(z + 4 * near("nape"), plane),
        "throat": best(-z + 4 * near("throat"), plane),
        "breast": best(-z + 4 * near("breast"), plane),
        "belly": best(-z + 4 * near("belly"), plane),
        "back": best(z + 4 * near("back"), plane & body),
        "left_eye": best(x + 4 * near("eye"), head & (x > 0)),
        "left_leg": best(-z + 0.5 * x + 4 * near("leg"), body & (x > 0)),
        "left_wing": best(x, x > 0),
    }
    for side in ("eye", "leg", "wing"):
        index[f"right_{side}"] = int(mirror_index[index[f"left_{side}"]])
    return [index[name] for name in CUB_KEYPOINT_NAMES]
