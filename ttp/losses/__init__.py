"""Training objectives of TTP (import ``ttp.geometry``, ``ttp.solvers``, ``ttp.render``; never
models or data).

Each loss is a function ``<name>_loss(..., reduction="mean")`` that computes one value per
sample and reduces it over the batch (``"none"`` returns the ``(B,)`` values, ``"mean"`` and
``"sum"`` a scalar); :class:`ARAPLoss` is the one module, because it precomputes the template's
cotangent weights. Rendered silhouettes, renders and z-buffer visibilities come in as tensors,
so the losses work with any rasteriser. Image coordinates are NDC (:doc:`/conventions`).

- silhouette: :func:`silhouette_distance_field`, :func:`chamfer_consistency_loss`,
  :func:`chamfer_coverage_loss`, :func:`mask_loss`, :func:`soft_iou_loss`;
- correspondences: :func:`cycle_loss`, :func:`visibility_loss`,
  :func:`keypoint_reprojection_loss`;
- equivariance: :func:`random_affine_ndc` (with :func:`random_affine_matrices`,
  :class:`AffineWarp`, :func:`warp_affine_ndc`, :func:`pixel_matrix_to_ndc`),
  :func:`equivariance_loss`, :func:`camera_flip_loss`;
- shape: :class:`ARAPLoss`, :func:`deformation_loss`;
- camera: :func:`camera_loss` (supervision by ground-truth cameras, for oracle runs);
- texture: :func:`texture_l1_loss`, :func:`texture_ssim_loss`, :func:`perceptual_loss`.

Example:
    >>> import torch
    >>> from ttp.losses import chamfer_consistency_loss, silhouette_distance_field
    >>> mask = torch.zeros(1, 8, 8)
    >>> mask[0, 2:6, 2:6] = 1.0
    >>> field = silhouette_distance_field(mask)  # once per mask, with the data
    >>> chamfer_consistency_loss(torch.zeros(1, 5, 2), field)
    tensor(0.)
"""

from .arap import ARAPLoss
from .camera import camera_loss
from .correspondence import cycle_loss, keypoint_reprojection_loss, visibility_loss
from .equivariance import (
    AffineWarp,
    camera_flip_loss,
    equivariance_loss,
    pixel_matrix_to_ndc,
    random_affine_matrices,
    random_affine_ndc,
    warp_affine_ndc,
)
from .shape import deformation_loss
from .silhouette import (
    chamfer_consistency_loss,
    chamfer_coverage_loss,
    mask_loss,
    silhouette_distance_field,
    soft_iou_loss,
)
from .texture import perceptual_loss, texture_l1_loss, texture_ssim_loss

__all__ = [
    "ARAPLoss",
    "AffineWarp",
    "camera_flip_loss",
    "camera_loss",
    "chamfer_consistency_loss",
    "chamfer_coverage_loss",
    "cycle_loss",
    "deformation_loss",
    "equivariance_loss",
    "keypoint_reprojection_loss",
    "mask_loss",
    "perceptual_loss",
    "pixel_matrix_to_ndc",
    "random_affine_matrices",
    "random_affine_ndc",
    "silhouette_distance_field",
    "soft_iou_loss",
    "texture_l1_loss",
    "texture_ssim_loss",
    "visibility_loss",
    "warp_affine_ndc",
]
