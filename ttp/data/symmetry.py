"""Mirror symmetry of templates and keypoints: the vertex mirror map of :math:`x \\mapsto -x`,
the left/right pairing of keypoint names, and the keypoints of mirrored images."""

from __future__ import annotations

import re
from collections.abc import Sequence

import torch

from ttp.geometry import check_tensor

__all__ = ["flip_keypoints", "keypoint_flip_from_names", "mirror_permutation"]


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


def flip_keypoints(
    keypoints: torch.Tensor, visibility: torch.Tensor, flip: torch.Tensor | tuple[int, ...]
) -> tuple[torch.Tensor, torch.Tensor]:
    """The keypoints of the horizontally mirrored images: x negated (NDC or any frame centred
    on the flip axis), then re-indexed by the flip permutation.

    Args:
        keypoints: (B, P, 2).
        visibility: (B, P).
        flip: (P,) the permutation (keypoint ``j`` of the mirror is keypoint ``flip[j]``).

    Returns:
        ``(keypoints (B, P, 2), visibility (B, P))`` of the mirrored images.

    Example:
        >>> kp = torch.tensor([[[0.5, 0.1], [-0.2, 0.3]]])
        >>> flip_keypoints(kp, torch.ones(1, 2), (1, 0))[0]
        tensor([[[ 0.2000,  0.3000],
                 [-0.5000,  0.1000]]])
    """
    flip = torch.as_tensor(flip, dtype=torch.int64, device=keypoints.device)
    mirrored = keypoints[:, flip] * keypoints.new_tensor([-1.0, 1.0])
    return mirrored, visibility[:, flip]
