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

from .bends import MODE_NAMES, PART_NAMES, bend_modes, part_weights
from .symmetry import keypoint_flip_from_names, mirror_permutation

__all__ = ["CategoryTemplate", "assemble_template", "load_template"]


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
        >>> from ttp.data import bird_template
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


def assemble_template(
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
    return assemble_template(
        verts.to(dtype), faces, mirror_index, names, kp.to(dtype), flip, name=name or stem
    )
