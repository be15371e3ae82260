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
  error after it; :func:`similarity_align_2d`: the 2D similarity with mirrors.
- :func:`hide_one_queries` / :func:`hide_one_predictions` / :func:`hide_one_pck`: the
  hide-one-keypoint reconstruction protocol, with :func:`procrustes_mean_2d`, its 2D
  baseline.

See the "Evaluation protocols" page of the documentation for the formulas and what may be
compared with what.

Example:
    >>> import torch
    >>> from ttp.metrics import nrsfm_error
    >>> shapes = torch.randn(5, 10, 3, dtype=torch.float64)
    >>> float(nrsfm_error(shapes, shapes)) < 1e-12
    True
"""

from .alignment import (
    Similarity2D,
    SimilarityAlignment,
    aligned_vertex_error,
    similarity_align,
    similarity_align_2d,
)
from .hide_one import (
    HideOneQueries,
    HideOneResult,
    hide_one_pck,
    hide_one_predictions,
    hide_one_queries,
    procrustes_mean_2d,
)
from .keypoints import keypoint_pck, keypoint_pck_per_keypoint, transfer_pck
from .mask import mask_iou
from .nrsfm import nrsfm_error, stack_frames, unstack_frames
from .rotation import rotation_error
from .voxel import solid_voxels, voxel_iou

__all__ = [
    "HideOneQueries",
    "HideOneResult",
    "Similarity2D",
    "SimilarityAlignment",
    "aligned_vertex_error",
    "hide_one_pck",
    "hide_one_predictions",
    "hide_one_queries",
    "keypoint_pck",
    "keypoint_pck_per_keypoint",
    "mask_iou",
    "nrsfm_error",
    "procrustes_mean_2d",
    "rotation_error",
    "similarity_align",
    "similarity_align_2d",
    "solid_voxels",
    "stack_frames",
    "transfer_pck",
    "unstack_frames",
    "voxel_iou",
]
