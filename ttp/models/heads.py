r"""The heads of :class:`~ttp.models.TTP`: image features to per-vertex points and visibilities.

- ``"linear"`` (the paper's): one linear layer on the flattened 4 x 4 x 256 map of
  :class:`~ttp.models.ResNet18Encoder`, :math:`u = \tanh(\cdot)`, :math:`v =
  \operatorname{sigmoid}(\cdot)`.
- ``"soft_argmax"`` (not the paper's): a spatial head. The trunk's stride-8 map (``layer2``)
  and its stride-32 map (``layer4``, upsampled) are fused by a 3 x 3 convolution, and a 1 x 1
  convolution gives every vertex a heatmap and a visibility map on a ``grid x grid`` lattice
  over the image. The point is the expectation of the lattice's cell centres under the
  heatmap's softmax (a soft-argmax, translation-equivariant, as keypoint detectors are), the
  visibility the sigmoid of the visibility map averaged under the same softmax. A learned
  per-vertex prior added to the heatmaps starts as a Gaussian bump at the same start points
  as the linear head's, so the first solves are well posed.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ttp.geometry.validation import check_tensor

__all__ = ["HEADS", "SoftArgmaxPointHead"]

#: the names of the heads
HEADS = ("linear", "soft_argmax")


class SoftArgmaxPointHead(nn.Module):
    """Per-vertex heatmaps on the encoder's stride-8 map, their soft-argmax as image points.

    Args:
        width: the encoder trunk's base width (``layer2`` has ``2 width`` channels, ``layer4``
            ``8 width``).
        start: (N, 2) NDC points the head starts at (the prior's bumps).
        grid: the lattice side (8 for 64 px images, whose ``layer2`` map is 8 x 8; larger
            maps are average-pooled to it).
        hidden: channels of the fused map.
        prior_width: the standard deviation of the prior's bumps, in cells.

    Example:
        >>> head = SoftArgmaxPointHead(4, torch.zeros(5, 2))
        >>> maps = {"layer2": torch.rand(2, 8, 8, 8), "layer4": torch.rand(2, 32, 2, 2)}
        >>> u, v = head(maps)
        >>> u.shape, v.shape
        (torch.Size([2, 5, 2]), torch.Size([2, 5]))
    """

    def __init__(
        self,
        width: int,
        start: torch.Tensor,
        *,
        grid: int = 8,
        hidden: int = 64,
        prior_width: float = 1.0,
    ) -> None:
        super().__init__()
        check_tensor(start, "start", ("N", 2))
        for name, value in (("width", width), ("grid", grid), ("hidden", hidden)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive int, got {value!r}")
        if not prior_width > 0:
            raise ValueError(f"prior_width: expected a positive number, got {prior_width!r}")
        num_verts = start.shape[0]
        dtype, device = start.dtype, start.device
        kw = {"dtype": dtype, "device": device}
        self.grid = grid
        self.fuse = nn.Sequential(
            nn.Conv2d(2 * width + 8 * width, hidden, 3, padding=1, **kw),
            nn.ReLU(inplace=True),
        )
        self.maps = nn.Conv2d(hidden, 2 * num_verts, 1, **kw)
        with torch.no_grad():
            self.maps.weight.mul_(0.1)
            self.maps.bias.zero_()
        centres = (2 * torch.arange(grid, **kw) + 1) / grid - 1  # NDC cell centres
        self.register_buffer("centres", centres)
        # prior logits: -d^2 / (2 w^2) in cells, about each start point
        cell = 2.0 / grid
        dx = (centres[None, None, :] - start[:, 0, None, None]) / cell  # (N, 1, G)
        dy = (centres[None, :, None] - start[:, 1, None, None]) / cell  # (N, G, 1)
        self.prior = nn.Parameter(-(dx.square() + dy.square()) / (2 * prior_width**2))

    def forward(self, features: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """The points and visibilities from the trunk's maps.

        Args:
            features: :meth:`~ttp.models.ResNet18Encoder.trunk_features`: ``"layer2"``
                (B, 2 width, H / 8, W / 8) and ``"layer4"`` (B, 8 width, H / 32, W / 32).

        Returns:
            ``(points (B, N, 2) NDC, visibility (B, N) in (0, 1))``.
        """
        missing = [k for k in ("layer2", "layer4") if k not in features]
        if missing:
            raise ValueError(f"features: expected the trunk's maps, missing {missing}")
        fine, coarse = features["layer2"], features["layer4"]
        coarse = F.interpolate(coarse, size=fine.shape[-2:], mode="bilinear", align_corners=False)
        x = self.fuse(torch.cat((fine, coarse), 1))
        if x.shape[-2:] != (self.grid, self.grid):
            x = F.adaptive_avg_pool2d(x, self.grid)
        maps = self.maps(x)
        batch, num_verts = maps.shape[0], self.prior.shape[0]
        logits, vis = maps.view(batch, 2, num_verts, self.grid, self.grid).unbind(1)
        weights = torch.softmax((logits + self.prior).flatten(2), -1).view_as(logits)
        x_coord = (weights.sum(-2) * self.centres).sum(-1)  # expectation over columns
        y_coord = (weights.sum(-1) * self.centres).sum(-1)  # over rows
        visibility = torch.sigmoid((weights * vis).flatten(2).sum(-1))
        return torch.stack((x_coord, y_coord), -1), visibility
