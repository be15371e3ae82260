r"""Category templates: a mesh with its mirror symmetry, named keypoints, part weights and
ground-truth deformation modes.

Every template lives in one canonical object frame, the frame of the CUB bird template: ``x``
runs left-right and the object is (roughly) symmetric under :math:`x \mapsto -x`; the object faces
``-y`` (the beak is the vertex of smallest ``y``, the tail of largest); ``+z`` is up. The bird's
own left is ``+x`` (the CUB parts "left eye", "left leg", "left wing" sit at ``+x``). Vertices are
normalised once (zero mean, unit RMS radius, :func:`~ttp.geometry.normalize_verts`).

The ground-truth deformation modes are smooth, part-like bends defined from the template's
bounding box in that frame (:func:`bend_modes`), so they apply to the procedural bird of
:func:`bird_template` and to a template read from a file (:func:`load_template`) alike.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ttp.geometry import (
    check_faces,
    check_tensor,
    keypoint_matrix,
    load_keypoints,
    load_mesh,
    normalize_verts,
)

__all__ = [
    "CUB_KEYPOINT_FLIP",
    "CUB_KEYPOINT_NAMES",
    "MODE_NAMES",
    "PART_NAMES",
    "CategoryTemplate",
    "bend_modes",
    "bird_template",
    "keypoint_flip_from_names",
    "load_template",
    "mirror_permutation",
    "part_weights",
]

#: the 15 CUB-200-2011 part names in CUB's order (``parts.txt``); the procedural bird uses them
CUB_KEYPOINT_NAMES = (
    "back",
    "beak",
    "belly",
    "breast",
    "crown",
    "forehead",
    "left_eye",
    "left_leg",
    "left_wing",
    "nape",
    "right_eye",
    "right_leg",
    "right_wing",
    "tail",
    "throat",
)

#: the horizontal-flip permutation of the 15 CUB parts: part ``j`` of a flipped image is part
#: ``CUB_KEYPOINT_FLIP[j]`` of the original, mirrored
CUB_KEYPOINT_FLIP = (0, 1, 2, 3, 4, 5, 10, 11, 12, 9, 6, 7, 8, 13, 14)

#: the parts of :func:`part_weights`, in order (the wings are one part: textures stay symmetric)
PART_NAMES = ("body", "head", "wings", "tail")

#: the ground-truth deformation modes of :func:`bend_modes`, in order
MODE_NAMES = ("wing_flap", "wing_sweep", "tail_lift", "head_turn", "head_nod", "body_arch")

# one unit of coefficient bends by this many radians (body_arch: lifts the ends by this much
# of the body length); coefficients are drawn in [-2, 2], see ttp.data.SyntheticCategory
_MODE_ANGLE = {
    "wing_flap": 0.3,
    "wing_sweep": 0.15,
    "tail_lift": 0.25,
    "head_turn": 0.3,
    "head_nod": 0.15,
    "body_arch": 0.04,
}


@dataclass(frozen=True)
class CategoryTemplate:
    """A category's template mesh with what the generator and the models need around it.

    Build one with :func:`bird_template` (procedural, needs no data) or :func:`load_template`
    (a mesh and keypoint file), or directly from tensors; the constructor checks the shapes.

    Args:
        verts: (N, 3) template vertices, canonical frame (see the module docstring),
            normalised to zero mean and unit RMS radius.
        faces: (F, 3) int64 faces, counter-clockwise seen from outside.
        mirror_index: (N,) int64, ``mirror_index[i]`` is the vertex nearest to vertex ``i``
            mirrored by :math:`x \\mapsto -x` (a permutation for an exactly symmetric mesh).
        keypoint_names: the P keypoint names.
        keypoints: (P, N) keypoint matrix, ``keypoints @ verts`` are the 3D keypoints
            (:func:`~ttp.geometry.keypoint_matrix`).
        keypoint_flip: (P,) int64 horizontal-flip permutation: keypoint ``j`` of the mirrored
            object is keypoint ``keypoint_flip[j]`` of the original.
        modes: (K, N, 3) ground-truth deformation modes, ``verts + coefficients @ modes``.
        mode_names: the K mode names.
        parts: (len(PART_NAMES), N) soft part weights (columns sum to one), for textures.
        name: a short name for messages and cache keys.

    Raises:
        ShapeError: a tensor of the wrong shape or sizes that do not agree.
        TypeError: a wrong dtype or a non-tensor.
        ValueError: names that do not match the tensors, or indices out of range.

    Example:
        >>> template = bird_template()
        >>> template.verts.shape, template.faces.shape, template.modes.shape
        (torch.Size([642, 3]), torch.Size([1280, 3]), torch.Size([6, 642, 3]))
        >>> template.keypoint_names[:3]
        ('back', 'beak', 'belly')
    """

    verts: torch.Tensor
    faces: torch.Tensor
    mirror_index: torch.Tensor
    keypoint_names: tuple[str, ...]
    keypoints: torch.Tensor
    keypoint_flip: torch.Tensor
    modes: torch.Tensor
    mode_names: tuple[str, ...]
    parts: torch.Tensor
    name: str = "template"

    def __post_init__(self) -> None:
        sizes = check_tensor(self.verts, "verts", ("N", 3))
        check_faces(self.faces, sizes["N"])
        check_tensor(self.mirror_index, "mirror_index", ("N",), floating=False, sizes=sizes)
        _check_index(self.mirror_index, "mirror_index", sizes["N"])
        object.__setattr__(self, "keypoint_names", tuple(self.keypoint_names))
        object.__setattr__(self, "mode_names", tuple(self.mode_names))
        sizes["P"] = len(self.keypoint_names)
        sizes["K"] = len(self.mode_names)
        check_tensor(self.keypoints, "keypoints", ("P", "N"), sizes=sizes)
        check_tensor(self.keypoint_flip, "keypoint_flip", ("P",), floating=False, sizes=sizes)
        _check_permutation(self.keypoint_flip, "keypoint_flip")
        check_tensor(self.modes, "modes", ("K", "N", 3), sizes=sizes)
        check_tensor(self.parts, "parts", (len(PART_NAMES), "N"), sizes=sizes)
        for name in ("keypoints", "modes", "parts"):
            t = getattr(self, name)
            if t.dtype != self.verts.dtype or t.device != self.verts.device:
                raise TypeError(
                    f"{name}: expected dtype {self.verts.dtype} on {self.verts.device} like "
                    f"verts, got {t.dtype} on {t.device}"
                )

    @property
    def num_verts(self) -> int:
        """N, the number of vertices."""
        return self.verts.shape[0]

    @property
    def num_keypoints(self) -> int:
        """P, the number of keypoints."""
        return len(self.keypoint_names)

    @property
    def num_modes(self) -> int:
        """K, the number of ground-truth deformation modes."""
        return len(self.mode_names)

    def deform(self, coefficients: torch.Tensor) -> torch.Tensor:
        r"""Deformed vertices :math:`V = T + \sum_k c_k B_k`.

        Args:
            coefficients: (B, K) mode coefficients.

        Returns:
            (B, N, 3) vertices, object frame.
        """
        check_tensor(coefficients, "coefficients", ("B", self.num_modes))
        offset = torch.einsum("bk,knc->bnc", coefficients, self.modes.to(coefficients))
        return self.verts.to(coefficients) + offset

    def mirror(self, verts: torch.Tensor) -> torch.Tensor:
        r"""The left-right mirror image, re-indexed: vertex ``i`` of the result is vertex
        ``mirror_index[i]`` with :math:`x \mapsto -x`. For a symmetric template,
        ``mirror(template.verts)`` equals ``template.verts``.

        Args:
            verts: (..., N, 3) vertices of this template's mesh.

        Returns:
            (..., N, 3) mirrored vertices.
        """
        check_tensor(verts, "verts", (..., self.num_verts, 3))
        flip = verts.new_tensor((-1.0, 1.0, 1.0))
        return verts[..., self.mirror_index.to(verts.device), :] * flip

    def keypoints_of(self, verts: torch.Tensor) -> torch.Tensor:
        """Keypoints of vertex arrays of this mesh (3D, or 2D projections).

        Args:
            verts: (..., N, C) per-vertex points.

        Returns:
            (..., P, C) keypoints, ``keypoints @ verts``.
        """
        check_tensor(verts, "verts", (..., self.num_verts, None))
        return self.keypoints.to(verts) @ verts

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> CategoryTemplate:
        """The same template on another device and/or with another floating dtype."""

        def move(t: torch.Tensor) -> torch.Tensor:
            return t.to(device=device, dtype=dtype if t.is_floating_point() else None)

        return CategoryTemplate(
            move(self.verts),
            move(self.faces),
            move(self.mirror_index),
            self.keypoint_names,
            move(self.keypoints),
            move(self.keypoint_flip),
            move(self.modes),
            self.mode_names,
            move(self.parts),
            self.name,
        )


def _check_index(index: torch.Tensor, name: str, n: int) -> None:
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= n):
        raise ValueError(
            f"{name}: expected indices in [0, {n}), got [{index.min()}, {index.max()}]"
        )


def _check_permutation(perm: torch.Tensor, name: str) -> None:
    p = perm.numel()
    if not torch.equal(perm.sort().values.cpu(), torch.arange(p)):
        raise ValueError(f"{name}: expected a permutation of 0..{p - 1}, got {perm.tolist()}")


# ---------------------------------------------------------------------------------------------
# symmetry


def mirror_permutation(verts: torch.Tensor) -> torch.Tensor:
    r"""For each vertex, the vertex nearest to its mirror image under :math:`x \mapsto -x`.

    On an exactly symmetric mesh this is the symmetry permutation (an involution); on a nearly
    symmetric one (the CUB bird template) it is the nearest-neighbour map, which need not be a
    permutation. Check its quality with ``(template.mirror(verts) - verts).norm(dim=-1)``.

    Args:
        verts: (N, 3) vertices.

    Returns:
        (N,) int64 indices.

    Note:
        Ties go to the lowest index; on an asymmetric mesh several vertices may share a mirror.

    Example:
        >>> verts = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.1, 0.0], [0.0, 1.0, 0.0]])
        >>> mirror_permutation(verts)
        tensor([1, 0, 2])
    """
    check_tensor(verts, "verts", ("N", 3))
    mirrored = verts * verts.new_tensor((-1.0, 1.0, 1.0))
    return torch.cdist(mirrored, verts).argmin(dim=1)


# a left/right marker: a leading or trailing word "left"/"right" (any case), or a single
# L/R before a separator or a capital ("LEye", "R_wing") or after a separator ("wing_l")
_SIDE = re.compile(
    r"^(?:(?i:left|right)(?=[_\-\s.]|[A-Z])|[LRlr](?=[_\-\s.]|[A-Z]))"
    r"|(?<=[_\-\s.])(?:(?i:left|right)|[LRlr])$"
)


def _swap_side(name: str) -> str | None:
    """``name`` with its left/right marker swapped, or None when it has none."""
    swap = {"left": "right", "right": "left", "l": "r", "r": "l"}

    def replace(m: re.Match) -> str:
        word = m.group(0)
        other = swap[word.lower()]
        if word.isupper():
            return other.upper()
        return other.capitalize() if word[0].isupper() else other

    out, count = _SIDE.subn(replace, name, count=1)
    return out if count else None


def keypoint_flip_from_names(names: Sequence[str]) -> tuple[int, ...] | None:
    """The horizontal-flip permutation read from left/right markers in the keypoint names.

    A name marked as one side is paired with the name marked as the other: a leading or
    trailing word ``left``/``right`` in any case (``left eye``, ``leftWing``, ``wing_right``), a
    leading ``L``/``R`` before a separator or a capital (``LEye``, ``R_wing``) or a trailing one
    after a separator (``wing_l``). Unmarked names (``leg``, ``rump``) map to themselves.

    Args:
        names: the keypoint names.

    Returns:
        The permutation, or None when a marked name has no partner or no name is marked.

    Example:
        >>> keypoint_flip_from_names(["Beak", "LEye", "REye", "Tail"])
        (0, 2, 1, 3)
        >>> keypoint_flip_from_names(["right wing", "rump", "left wing"])
        (2, 1, 0)
        >>> keypoint_flip_from_names(["beak", "tail"]) is None
        True
    """
    lookup = {n: i for i, n in enumerate(names)}
    perm, marked = [], False
    for name in names:
        other = _swap_side(name)
        if other is None:
            perm.append(lookup[name])
            continue
        if other not in lookup:
            return None
        marked = True
        perm.append(lookup[other])
    return tuple(perm) if marked else None


# ---------------------------------------------------------------------------------------------
# parts and bend modes


def _smoothstep(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    t = ((x - lo) / (hi - lo)).clamp(0, 1)
    return t * t * t * (t * (6 * t - 15) + 10)  # C2 "smootherstep"


class _Frame:
    """Bounding-box coordinates of a template in the canonical frame."""

    def __init__(self, verts: torch.Tensor) -> None:
        lo, hi = verts.amin(0), verts.amax(0)
        self.verts = verts
        self.length = float(hi[1] - lo[1])
        self.half_width = float(verts[:, 0].abs().amax())
        self.y_front = float(lo[1])
        self.z_mid = float(0.5 * (lo[2] + hi[2]))
        # 0 at the front tip (beak), 1 at the back tip (tail)
        self.along = (verts[:, 1] - lo[1]) / (hi[1] - lo[1])
        self.side = verts[:, 0].abs() / self.half_width  # 0 on the symmetry plane, 1 at the tips

    def y_at(self, along: float) -> float:
        return self.y_front + along * self.length


def part_weights(verts: torch.Tensor) -> torch.Tensor:
    """Soft part weights of a template in the canonical frame, from its bounding box.

    The head is the front 30% of the length, the tail the back 25%, the wings what lies beyond
    45% of the half-width (away from head and tail), the body the rest; each boundary is a
    smooth ramp, and the weights are functions of :math:`|x|`, so they are mirror-symmetric.

    Args:
        verts: (N, 3) vertices, canonical frame.

    Returns:
        (4, N) weights of ``PART_NAMES`` (body, head, wings, tail), non-negative, summing to
        one over the parts.

    Example:
        >>> template = bird_template()
        >>> weights = part_weights(template.verts)
        >>> weights.shape, torch.allclose(weights.sum(0), torch.ones(642))
        (torch.Size([4, 642]), True)
    """
    check_tensor(verts, "verts", ("N", 3))
    f = _Frame(verts)
    head = 1 - _smoothstep(f.along, 0.24, 0.34)
    tail = _smoothstep(f.along, 0.7, 0.8)
    wings = _smoothstep(f.side, 0.4, 0.55) * (1 - head) * (1 - tail)
    body = (1 - head) * (1 - tail) - wings
    return torch.stack((body, head, wings, tail)).clamp(min=0)


def _rotation_field(
    verts: torch.Tensor, weight: torch.Tensor, axis: torch.Tensor, pivot: torch.Tensor
) -> torch.Tensor:
    """Infinitesimal rotation about ``axis`` (N, 3) through ``pivot`` (N, 3), weighted (N,)."""
    return weight[:, None] * torch.linalg.cross(axis, verts - pivot, dim=-1)


def bend_modes(verts: torch.Tensor) -> torch.Tensor:
    r"""The ground-truth deformation modes: smooth, part-like bends of a template.

    Each mode is the linearised rotation of a part about a joint, weighted by a smooth part
    weight (a "smootherstep" ramp of the bounding-box coordinates, as in :func:`part_weights`),

    .. math::
        B_k(X) = w_k(X)\, \theta_k\, a_k \times (X - p_k),

    with the joint axis :math:`a_k`, pivot :math:`p_k` and unit angle :math:`\theta_k` (radians
    per unit coefficient) of ``MODE_NAMES``:

    - ``wing_flap``: both wings up or down about the fore-aft axis at their roots (0.3);
    - ``wing_sweep``: both wings forward or back about the vertical axis (0.15);
    - ``tail_lift``: the tail up or down about the left-right axis at its base (0.25);
    - ``head_turn``: the head left or right about the vertical axis at the neck (0.3);
    - ``head_nod``: the head up or down about the left-right axis at the neck (0.15);
    - ``body_arch``: head and tail ends up or down, a quadratic bend along the body that
      lifts the ends by 0.04 of the body length.

    All but ``head_turn`` are mirror-symmetric (:math:`B(PX) = P B(X)` with
    :math:`P = \operatorname{diag}(-1, 1, 1)`); ``head_turn`` is antisymmetric, so the mirror
    image of an instance is an instance with that coefficient negated. None is rigid.

    Args:
        verts: (N, 3) template vertices, canonical frame, normalised.

    Returns:
        (6, N, 3) modes, the displacement of one unit of each coefficient.

    Example:
        >>> template = bird_template()
        >>> bend_modes(template.verts).shape
        torch.Size([6, 642, 3])
    """
    check_tensor(verts, "verts", ("N", 3))
    f = _Frame(verts)
    zero = torch.zeros_like(verts[:, 0])
    sign = torch.where(verts[:, 0] >= 0, 1.0, -1.0).to(verts)

    def axis(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return torch.stack((x, y, z), -1)  # (N,) each to (N, 3)

    neck_y = f.y_at(0.3)
    tail_y = f.y_at(0.75)
    root_x = 0.45 * f.half_width
    weights = part_weights(verts)
    head, wings, tail = weights[1], weights[2], weights[3]
    # only the outer part of a wing moves: the root stays attached to the body
    wing = wings * _smoothstep(f.side, 0.45, 0.7)
    modes = {}
    pivot = axis(sign * root_x, zero, zero + f.z_mid)
    modes["wing_flap"] = _rotation_field(verts, wing, axis(zero, -sign, zero), pivot)
    modes["wing_sweep"] = _rotation_field(verts, wing, axis(zero, zero, sign), pivot)
    pivot = axis(zero, zero + tail_y, zero + f.z_mid)
    modes["tail_lift"] = _rotation_field(verts, tail, axis(zero + 1, zero, zero), pivot)
    pivot = axis(zero, zero + neck_y, zero + f.z_mid)
    modes["head_turn"] = _rotation_field(verts, head, axis(zero, zero, zero + 1), pivot)
    modes["head_nod"] = _rotation_field(verts, head, axis(zero - 1, zero, zero), pivot)
    centre = f.y_at(0.5)
    arch = ((verts[:, 1] - centre) / (0.5 * f.length)) ** 2
    modes["body_arch"] = axis(zero, zero, (arch - arch.mean()) * f.length)
    return torch.stack([modes[name] * _MODE_ANGLE[name] for name in MODE_NAMES])


# ---------------------------------------------------------------------------------------------
# the procedural bird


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
        ab, bc, ca = (len(verts) + inverse.reshape(-1, 3)).unbind(1)
        a, b, c = faces.unbind(1)
        faces = torch.stack(
            (
                torch.stack((a, ab, ca), 1),
                torch.stack((b, bc, ab), 1),
                torch.stack((c, ca, bc), 1),
                torch.stack((ab, bc, ca), 1),
            ),
            1,
        ).reshape(-1, 3)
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
    w = _smoothstep(ax, 0.66, 0.98)
    x = x + 0.85 * w
    y = y * (1 - 0.6 * w) + 0.28 * w * w
    z = z * (1 - 0.9 * w) + 0.25 * w
    # neck and head: the front cap narrowed, then raised and rounded
    n = _smoothstep(-py, 0.45, 0.7)
    x = x * (1 - 0.3 * n)
    z = z * (1 - 0.3 * n)
    h = _smoothstep(-py, 0.62, 0.9)
    y = y - 0.15 * h
    z = z + 0.42 * h
    x = x * (1 + 0.35 * h)
    z = z * (1 + 0.35 * h) - 0.0 * h
    # beak: the front tip drawn out to a point
    b = _smoothstep(-py, 0.92, 1.0)
    y = y - 0.45 * b
    x = x * (1 - 0.8 * b)
    z = (z - 0.42) * (1 - 0.8 * b) + 0.42 - 0.04 * b
    # tail: the back cap drawn out, flattened and fanned
    t = _smoothstep(py, 0.6, 0.95)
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
    return _assemble(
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
    f = _Frame(verts)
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


def _assemble(
    verts: torch.Tensor,
    faces: torch.Tensor,
    mirror_index: torch.Tensor,
    names: Sequence[str],
    keypoints: torch.Tensor,
    keypoint_flip: torch.Tensor,
    name: str,
) -> CategoryTemplate:
    device = verts.device
    return CategoryTemplate(
        verts=verts,
        faces=faces.to(device),
        mirror_index=mirror_index.to(device),
        keypoint_names=tuple(names),
        keypoints=keypoints.to(device),
        keypoint_flip=keypoint_flip.to(device=device, dtype=torch.int64),
        modes=bend_modes(verts),
        mode_names=MODE_NAMES,
        parts=part_weights(verts),
        name=name,
    )


# ---------------------------------------------------------------------------------------------
# a template from file


def load_template(
    mesh: str | os.PathLike,
    keypoints: str | os.PathLike | None = None,
    *,
    keypoint_flip: Sequence[int] | None = None,
    name: str | None = None,
    dtype: torch.dtype = torch.float32,
) -> CategoryTemplate:
    """A template from a mesh file and a keypoint file, e.g. the CUB bird of the original TTP.

    The mesh is read with :func:`~ttp.geometry.load_mesh` (vertex order kept) and normalised;
    it must already be in the canonical frame (left-right along ``x``, facing ``-y``, up ``+z``),
    as the CUB bird template is. The mirror map is :func:`mirror_permutation` (nearest
    neighbour of :math:`x \\mapsto -x`; check ``template.mirror(template.verts)`` for how
    symmetric the mesh really is), the modes :func:`bend_modes` and the part weights
    :func:`part_weights` of this mesh.

    The keypoint flip permutation is, in this order of preference: ``keypoint_flip``; the
    pairing of left/right names (:func:`keypoint_flip_from_names`, which gives
    ``CUB_KEYPOINT_FLIP`` for the CUB file ``bird_keypoints.json``); or, when the names say
    nothing, the nearest mirrored keypoint.

    Args:
        mesh: the mesh file (OBJ, OFF, PLY, ...).
        keypoints: a JSON object of keypoint name -> vertex index (or list of indices, averaged),
            read with :func:`~ttp.geometry.load_keypoints`; None for no keypoints.
        keypoint_flip: the horizontal-flip permutation of the keypoints, if known.
        name: the template name; the file stem by default.
        dtype: the floating dtype.

    Returns:
        The template.

    Raises:
        FileNotFoundError: a file does not exist.
        ValueError: a keypoint index out of range, or ``keypoint_flip`` not a permutation of
            the right length.

    Note:
        The CUB bird template is only roughly symmetric: its nearest mirrored vertex is up to
        0.18 away (mean 0.047, in units of the RMS radius), its mirror map is not a
        permutation (479 distinct targets of 642), and its keypoint pairs are not mirror
        images. Its wings are folded against the body, so ``wing_flap`` and ``wing_sweep`` near
        ``|c| = 2`` push them slightly into the flanks (a few dozen of the 1280 faces), which
        the z-buffer renders without harm.
    """
    verts, faces = load_mesh(mesh, dtype=torch.float64)
    verts = normalize_verts(verts)
    if keypoints is None:
        names, indices = [], []
    else:
        if not os.path.isfile(os.fspath(keypoints)):
            raise FileNotFoundError(f"keypoints: no keypoint file at {os.fspath(keypoints)!r}")
        names, indices = load_keypoints(keypoints)
    kp = keypoint_matrix(indices, verts.shape[0], dtype=torch.float64)
    if keypoint_flip is None:
        keypoint_flip = keypoint_flip_from_names(names)
    if keypoint_flip is None:
        points = kp @ verts
        keypoint_flip = mirror_permutation(points).tolist() if names else []
    if len(keypoint_flip) != len(names):
        raise ValueError(
            f"keypoint_flip: expected {len(names)} entries (one per keypoint), "
            f"got {len(keypoint_flip)}"
        )
    flip = torch.as_tensor(list(keypoint_flip), dtype=torch.int64)
    mirror_index = mirror_permutation(verts)
    stem = os.path.splitext(os.path.basename(os.fspath(mesh)))[0]
    return _assemble(
        verts.to(dtype), faces, mirror_index, names, kp.to(dtype), flip, name=name or stem
    )
