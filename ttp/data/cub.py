"""CUB-200-2011 keypoint annotations as arrays: the parser, the split and box normalisation,
and a synthetic stand-in with the same layout (flip augmentation is
:func:`~ttp.data.flip_keypoints`, with the permutation read here).

The annotation files (``part_locs.txt``, ``bounding_boxes.txt``, ``image_class_labels.txt``,
``parts.txt``, and optionally CMR's ``cmr_sfm/anno_train.mat``) are read in image-id order;
the 15 parts keep CUB's order, and their left/right flip permutation is read from their names
(:func:`~ttp.data.keypoint_flip_from_names`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .symmetry import keypoint_flip_from_names

__all__ = [
    "CUB_KEYPOINT_FLIP",
    "CUB_KEYPOINT_NAMES",
    "CUBKeypoints",
    "cub_split",
    "load_cub_keypoints",
    "normalize_by_box",
    "synthetic_cub_keypoints",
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
_NUM_PARTS = len(CUB_KEYPOINT_FLIP)


@dataclass(frozen=True)
class CUBKeypoints:
    """The keypoint annotations of N images.

    Attributes:
        points: (N, P, 2) pixel coordinates (0 where invisible).
        visible: (N, P) 0/1.
        box: (N, 4) bounding boxes ``x, y, width, height``, pixels.
        classes: (N,) class labels (1-based in CUB).
        names: the P part names.
        flip: the parts' horizontal-flip permutation.
        sfm_shape: (P, 3) CMR's structure-from-motion mean shape, or None.
        true_shape: (P, 3) the generating shape of synthetic data, or None.
    """

    points: np.ndarray
    visible: np.ndarray
    box: np.ndarray
    classes: np.ndarray
    names: tuple[str, ...]
    flip: tuple[int, ...]
    sfm_shape: np.ndarray | None = None
    true_shape: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)


def _table(path: Path, columns: int, dtype: type = float) -> np.ndarray:
    """A whitespace table of ``columns`` numbers per row, or a ValueError naming the file."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found (a CUB-200-2011 annotation file)")
    try:
        table = np.loadtxt(path, dtype=dtype, ndmin=2)
    except ValueError as error:
        raise ValueError(f"{path}: not a table of numbers ({error})") from None
    if table.shape[1] != columns:
        raise ValueError(f"{path}: expected {columns} columns per row, got {table.shape[1]}")
    return table


def _by_image_id(table: np.ndarray, path: Path, count: int) -> np.ndarray:
    """The rows of a one-row-per-image table in image-id order (ids 1..count)."""
    table = table[np.argsort(table[:, 0], kind="stable")]
    if not np.array_equal(table[:, 0], np.arange(1, count + 1)):
        raise ValueError(f"{path}: expected one row for each image id 1..{count}")
    return table


def load_cub_keypoints(root: str | Path) -> CUBKeypoints:
    """Read the CUB-200-2011 keypoint annotations under ``root``.

    Args:
        root: the folder with ``part_locs.txt`` (``image_id part_id x y visible``),
            ``bounding_boxes.txt`` (``image_id x y width height``), ``image_class_labels.txt``
            (``image_id class_id``), ``parts.txt`` (``part_id name``) and optionally
            ``cmr_sfm/anno_train.mat`` (CMR's SfM annotation, whose ``S`` is the mean shape).

    Returns:
        :class:`CUBKeypoints` in image-id order.

    Raises:
        FileNotFoundError: a required file is missing.
        ValueError: a file that is not a table of the expected columns, or whose rows do not
            cover the images once (each image ``P`` parts, one box, one label).
    """
    root = Path(root)
    names_file = root / "parts.txt"
    if not names_file.is_file():
        raise FileNotFoundError(f"{names_file}: not found (a CUB-200-2011 annotation file)")
    lines = [line for line in names_file.read_text().splitlines() if line.strip()]
    fields = [line.split(maxsplit=1) for line in lines]
    names = tuple(f[1].strip() for f in fields if len(f) == 2)
    if len(names) != len(lines):
        raise ValueError(f"{names_file}: expected '<part_id> <name>' on every line")
    flip = keypoint_flip_from_names(names)
    if flip is None:
        raise ValueError(f"{names_file}: the part names do not pair left with right")
    count_parts = len(names)
    parts_file = root / "part_locs.txt"
    parts = _table(parts_file, 5)
    ids = parts[:, 0].astype(np.int64)
    n = int(ids.max()) if len(ids) else 0
    if parts.shape[0] != n * count_parts:
        raise ValueError(f"{parts_file}: expected {count_parts} parts for each image id 1..{n}")
    parts = parts[np.lexsort((parts[:, 1], ids))].reshape(n, count_parts, 5)
    if not np.array_equal(parts[:, :, 1], np.tile(np.arange(1, count_parts + 1), (n, 1))):
        raise ValueError(f"{parts_file}: expected each part id once per image")
    boxes_file = root / "bounding_boxes.txt"
    boxes = _by_image_id(_table(boxes_file, 5), boxes_file, n)
    labels_file = root / "image_class_labels.txt"
    labels = _by_image_id(_table(labels_file, 2, np.int64), labels_file, n)
    sfm = None
    mat = root / "cmr_sfm" / "anno_train.mat"
    if mat.is_file():
        import scipy.io

        try:
            sfm = np.asarray(scipy.io.loadmat(mat, struct_as_record=False, squeeze_me=True)["S"]).T
        except (ValueError, KeyError, OSError) as error:
            raise ValueError(
                f"{mat}: not CMR's SfM annotation with a shape 'S' ({error})"
            ) from None
    return CUBKeypoints(
        points=parts[..., 2:4],
        visible=parts[..., 4],
        box=boxes[:, 1:5],
        classes=labels[:, 1],
        names=names,
        flip=flip,
        sfm_shape=sfm,
    )


def cub_split(classes: np.ndarray) -> np.ndarray:
    """(N,) bool, True for test: within each class, the images in the given (image-id) order
    alternate train, test, train, ..., so that about half of every class is in each split.

    Example:
        >>> cub_split(np.array([1, 1, 2, 1, 2]))
        array([False,  True, False, False,  True])
    """
    test = np.zeros(len(classes), dtype=bool)
    for c in np.unique(classes):
        members = np.nonzero(classes == c)[0]
        test[members[1::2]] = True
    return test


def normalize_by_box(points: np.ndarray, visible: np.ndarray, box: np.ndarray) -> torch.Tensor:
    """(N, P, 2) float64 keypoints ``2 (p - box centre) / max(w, h)`` (0 where invisible):
    the box's longer side spans 2 units, the frame of the PCK thresholds.

    Example:
        >>> box = np.array([[0.0, 0.0, 20.0, 10.0]])  # x, y, width, height
        >>> normalize_by_box(np.array([[[20.0, 10.0]]]), np.ones((1, 1)), box)
        tensor([[[1., 0.]]], dtype=torch.float64)
    """
    centre = box[:, :2] + 0.5 * box[:, 2:]
    size = box[:, 2:].max(-1)
    u = 2.0 * (points - centre[:, None]) / size[:, None, None]
    return torch.as_tensor(u * visible[..., None], dtype=torch.float64)


def _symmetric(points: np.ndarray) -> np.ndarray:
    """(..., 15, 3) the flip-symmetric part: midline parts at x = 0, pairs mirrored in x."""
    mirrored = points[..., list(CUB_KEYPOINT_FLIP), :] * np.array([-1.0, 1.0, 1.0])
    return 0.5 * (points + mirrored)


def _axis_rotation(axis: int, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    i, j = [a for a in range(3) if a != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def synthetic_cub_keypoints(seed: int, images: int = 600, modes: int = 2) -> CUBKeypoints:
    """A CUB-like keypoint set drawn from a random flip-symmetric 3D keypoint model.

    A random template of 15 points, symmetric under :data:`CUB_KEYPOINT_FLIP` (so that the flip
    augmentation is exact), and ``modes`` random symmetric modes; each image draws
    coefficients (standard deviation 0.15 of the template's RMS radius), a rotation (tilts of
    standard deviation 0.4 rad about x and y, then a uniform angle about z, the viewing axis:
    an in-plane turn of the image, so the out-of-plane views vary by the tilts only), a scale
    and a translation, noise of 0.5 % of the box, and hides 20 % of the parts at random (at
    least 6 stay visible). Pixel coordinates around (200, 200); the box is the box of all 15
    projections; ten classes in turn.

    Args:
        seed: the seed of NumPy's generator.
        images: N.
        modes: the number of modes.

    Returns:
        :class:`CUBKeypoints` with ``true_shape`` the template.
    """
    rng = np.random.default_rng(seed)
    template = _symmetric(rng.normal(size=(_NUM_PARTS, 3)))
    template[[6, 7, 8], 0] = np.abs(template[[6, 7, 8], 0]) + 0.3
    template[[10, 11, 12], 0] = -template[[6, 7, 8], 0]
    template -= template.mean(0)
    template /= np.sqrt((template**2).sum(-1).mean())
    basis = _symmetric(rng.normal(size=(modes, _NUM_PARTS, 3)))
    basis /= np.sqrt((basis**2).sum(-1).mean(-1))[:, None, None]
    coeffs = 0.15 * rng.normal(size=(images, modes))
    shapes = template + np.einsum("nk,kpd->npd", coeffs, basis)
    yaw = rng.uniform(-math.pi, math.pi, images)
    tilt = rng.normal(scale=0.4, size=(images, 2))
    rotation = np.stack(
        [
            _axis_rotation(2, a) @ _axis_rotation(0, b) @ _axis_rotation(1, c)
            for a, (b, c) in zip(yaw, tilt, strict=True)
        ]
    )
    scale = rng.uniform(60.0, 140.0, images)
    translation = rng.uniform(150.0, 250.0, (images, 2))
    points = scale[:, None, None] * np.einsum("nij,npj->npi", rotation[:, :2], shapes)
    points += translation[:, None]
    lo, hi = points.min(1), points.max(1)
    points += 0.005 * (hi - lo).max(-1)[:, None, None] * rng.normal(size=points.shape)
    visible = (rng.uniform(size=(images, _NUM_PARTS)) > 0.2).astype(np.float64)
    for i in np.nonzero(visible.sum(1) < 6)[0]:
        visible[i, rng.choice(_NUM_PARTS, 6, replace=False)] = 1.0
    return CUBKeypoints(
        points=points * visible[..., None],
        visible=visible,
        box=np.concatenate([lo, hi - lo], -1),
        classes=np.arange(images) % 10 + 1,
        names=tuple(f"part {i + 1}" for i in range(_NUM_PARTS)),
        flip=CUB_KEYPOINT_FLIP,
        true_shape=template,
    )
