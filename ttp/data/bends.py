r"""Soft part weights and the ground-truth bend modes of a template, from its bounding box in
the canonical frame (``x`` left-right, facing ``-y``, ``+z`` up; see :mod:`ttp.data.template`),
so that they apply to the procedural bird and to a template read from a file alike."""

from __future__ import annotations

import torch

from ttp.geometry import check_tensor

__all__ = [
    "MODE_NAMES",
    "PART_NAMES",
    "BoundingFrame",
    "bend_modes",
    "part_weights",
    "smootherstep",
]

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


def smootherstep(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """The C2 "smootherstep" ramp from 0 at ``lo`` to 1 at ``hi`` (clamped outside)."""
    t = ((x - lo) / (hi - lo)).clamp(0, 1)
    return t * t * t * (t * (6 * t - 15) + 10)  # C2 "smootherstep"


class BoundingFrame:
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
        >>> from ttp.data import bird_template
        >>> template = bird_template()
        >>> weights = part_weights(template.verts)
        >>> weights.shape, torch.allclose(weights.sum(0), torch.ones(642))
        (torch.Size([4, 642]), True)
    """
    check_tensor(verts, "verts", ("N", 3))
    f = BoundingFrame(verts)
    head = 1 - smootherstep(f.along, 0.24, 0.34)
    tail = smootherstep(f.along, 0.7, 0.8)
    wings = smootherstep(f.side, 0.4, 0.55) * (1 - head) * (1 - tail)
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
        >>> from ttp.data import bird_template
        >>> template = bird_template()
        >>> bend_modes(template.verts).shape
        torch.Size([6, 642, 3])
    """
    check_tensor(verts, "verts", ("N", 3))
    f = BoundingFrame(verts)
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
    wing = wings * smootherstep(f.side, 0.45, 0.7)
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
