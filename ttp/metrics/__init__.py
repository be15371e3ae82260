"""Evaluation protocols of the field, reproduced exactly (imports only ``ttp.geometry``).

- :func:`nrsfm_error`: the NR-SfM benchmark's e3D (Akhter et al.; Dai et al.), with
  :func:`stack_frames` / :func:`unstack_frames` for the benchmark's ``3F x P`` layout.
- :func:`mask_iou`: the soft silhouette IoU of CMR and TTP.
- :func:`keypoint_pck` / :func:`keypoint_pck_per_keypoint`: CMR / TTP keypoint PCK
  (bounding-box normalised, macro-averaged over keypoints); :func:`transfer_pck`: CSM
  keypoint-transfer PCK (image-size normalised, over all transfers). Not comparable.
- :func:`voxel_iou` / :func:`solid_voxels`: the PASCAL3D+ 3D IoU of Tulsiani et al. and CMR.
- :func:`rotation_error`: the geodesic viewpoint error.
- :func:`similarity_align` / :func:`aligned_vertex_error`: Umeyama alignment and the vertex
  error after it.

See the "Evaluation protocols" page of the documentation for the formulas and what may be
compared with what.

Example:
    >>> import torch
    >>> from ttp.metrics import nrsfm_error
    >>> shapes = torch.randn(5, 10, 3, dtype=torch.float64)
    >>> float(nrsfm_error(shapes, shapes)) < 1e-12
    True
"""

from .alignment import SimilarityAlignment, aligned_vertex_error, similarity_align
from .keypoints import keypoint_pck, keypoint_pck_per_keypoint, transfer_pck
from .mask import mask_iou
from .nrsfm import nrsfm_error, stack_frames, unstack_frames
from .rotation import rotation_error
from .voxel import solid_voxels, voxel_iou

__all__ = [
    "SimilarityAlignment",
    "aligned_vertex_error",
    "keypoint_pck",
    "keypoint_pck_per_keypoint",
    "mask_iou",
    "nrsfm_error",
    "rotation_error",
    "similarity_align",
    "solid_voxels",
    "stack_frames",
    "transfer_pck",
    "unstack_frames",
    "voxel_iou",
]
