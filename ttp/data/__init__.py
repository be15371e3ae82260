"""Datasets: the synthetic deformable category and image collections on disk (may import every
library layer but models).

- :func:`bird_template`: the procedural bird, the embedded default category (642 vertices,
  exactly mirror-symmetric, 15 CUB-named keypoints, six ground-truth bend modes);
  :func:`load_template` reads a template from a mesh and keypoint file (the CUB bird of TTP),
  and :class:`CategoryTemplate` holds either.
- :class:`SyntheticCategory`: posed, deformed, textured renders of a template with their ground
  truth (camera, coefficients, vertices, visibilities), deterministic per ``(seed, split,
  index)``, on the fly or cached to disk; :class:`PoseDistribution` sets the viewpoints.
- :class:`ImageCollection`: images, masks, keypoints and boxes on disk in the CUB layout, cropped
  square around the box, resized, optionally flipped with the keypoint permutation;
  :func:`write_image_collection` writes samples in that layout.

Example:
    >>> from ttp.data import SyntheticCategory
    >>> data = SyntheticCategory("val", size=2, image_size=32, progress=False)
    >>> sorted(data[0])[:4]
    ['bbox', 'coefficients', 'image', 'index']
"""

from .collection import ImageCollection, write_image_collection
from .synthetic import PoseDistribution, SyntheticCategory, camera_from_batch
from .template import (
    CategoryTemplate,
    bend_modes,
    bird_template,
    keypoint_flip_from_names,
    load_template,
    mirror_permutation,
    part_weights,
)

__all__ = [
    "CategoryTemplate",
    "ImageCollection",
    "PoseDistribution",
    "SyntheticCategory",
    "bend_modes",
    "bird_template",
    "camera_from_batch",
    "keypoint_flip_from_names",
    "load_template",
    "mirror_permutation",
    "part_weights",
    "write_image_collection",
]
