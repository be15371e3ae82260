r"""Image collections on disk in the CUB-200-2011 layout: images, masks, keypoints and boxes.

The layout (every text file is CUB's; ids are integers, 1-based in CUB)::

    root/
        images.txt                 <image_id> <relative path>     (optional, see below)
        images/<relative path>     the images (any format OpenCV reads)
        segmentations/<relative path, suffix .png>
                                   masks: grey levels 0..255, read as a float in [0, 1]
        bounding_boxes.txt         <image_id> <x> <y> <width> <height>   (optional)
        parts/parts.txt            <part_id> <name ...>                  (optional)
        parts/part_locs.txt        <image_id> <part_id> <x> <y> <visible> (optional)
        train_test_split.txt       <image_id> <is_training_image>        (optional)

Without ``images.txt`` the images are every file under ``images/`` in sorted order, with ids
1, 2, ... . Without ``bounding_boxes.txt`` each box is the tight box of the mask (pixels above
0.5). Without ``parts/part_locs.txt`` samples have no keypoints (``P = 0``). ``part_locs.txt``
and ``parts.txt`` may also sit directly in ``root``.

Pixel coordinates follow OpenCV: pixel ``(i, j)`` has its centre at ``(x, y) = (j, i)``, so the
image spans ``[-0.5, W - 0.5]``; keypoints are points in those coordinates, and a box
``(x, y, w, h)`` spans ``[x - 0.5, x - 0.5 + w]`` horizontally (its ``x`` is the centre of its
first pixel column). Invisible keypoints (``visible = 0``, CUB writes ``0 0 0``) come out at
NDC ``(0, 0)``. In the crop everything is NDC (x right, y down, pixel centres as in
``grid_sample(align_corners=False)``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from ttp._optional import require
from ttp.geometry import ShapeError, check_choice, check_tensor

from ._common import as_index, splitmix64
from .symmetry import keypoint_flip_from_names

__all__ = ["ImageCollection", "write_image_collection"]

_SPLITS = ("train", "val", "test", "all")
_IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


def _read_table(path: Path, min_columns: int) -> list[list[str]]:
    rows = []
    with open(path) as fh:
        for number, line in enumerate(fh, 1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) < min_columns:
                raise ValueError(
                    f"{path}: line {number} has {len(parts)} fields, expected {min_columns}"
                )
            rows.append(parts)
    return rows


def _first_file(root: Path, *names: str) -> Path | None:
    for name in names:
        if (root / name).is_file():
            return root / name
    return None


def _split_of(image_id: int, is_train: bool | None) -> str:
    """The documented deterministic split of an image id (see :class:`ImageCollection`)."""
    h = splitmix64(image_id) % 10
    if is_train is None:
        return "val" if h == 0 else "test" if h == 1 else "train"
    if is_train:
        return "train"
    return "val" if h % 2 == 0 else "test"


class ImageCollection(torch.utils.data.Dataset):
    r"""Images with masks and optional keypoints on disk (the CUB layout), as square crops.

    Each image is cropped to a square around its box: the centre is the box's centre, the side
    is :math:`(1 + 2p) \max(w, h)` with ``p = padding`` (CMR's default 0.05 on each side), and
    parts of the square outside the image are zero (black, mask 0). The crop is resized to
    ``image_size`` (bilinear, with area averaging when shrinking by an integer factor or more,
    so there is no aliasing). With ``flip``, image and mask are mirrored horizontally, the
    keypoints' x negated and re-ordered by the flip permutation (keypoint ``j`` of the flipped
    sample is keypoint ``keypoint_flip[j]`` of the original), as for TTP's mirrored training
    samples.

    Splits: ``"all"``, or ``"train"``/``"val"``/``"test"``. With ``train_test_split.txt`` the
    training images are ``"train"`` and the others are halved into ``"val"`` and ``"test"`` by a
    hash of the image id. Without it (as for CUB here, whose official split file is not
    available offline), a hash of the id puts 80% in train, 10% in val, 10% in test. The hash is
    SplitMix64, so the split of an id never depends on the other ids.

    Each sample is a dict: ``"image"`` (3, S, S) float in [0, 1]; ``"mask"`` (S, S) float in
    [0, 1]; ``"keypoints"`` (P, 2) NDC in the crop; ``"keypoint_visibility"`` (P,) bool;
    ``"bbox"`` (4,) the box in the crop, ``(x_min, y_min, x_max, y_max)`` NDC; ``"index"`` ()
    int64 (the position in this split); ``"image_id"`` () int64; ``"flipped"`` () bool. These
    keys (minus the last two) are those of :class:`~ttp.data.SyntheticCategory`.

    Args:
        root: the collection directory.
        split: ``"train"``, ``"val"``, ``"test"`` or ``"all"``.
        image_size: ``S``, the side of the square crops.
        padding: ``p``, the fraction of the box's longer side added on each side.
        flip_probability: the probability that ``data[i]`` flips a sample (drawn from
            torch's global generator, so it differs per epoch and per DataLoader worker).
        keypoint_flip: the flip permutation of the P keypoints; None to pair the left/right
            names of ``parts.txt`` (:func:`~ttp.data.keypoint_flip_from_names`), or the identity
            when that finds no pairs.
        masks_dir: the name of the mask directory under ``root``.

    Raises:
        FileNotFoundError: ``root``, ``images/`` or ``masks_dir`` is missing, or an image has no
            mask.
        ValueError: an unknown split, bad sizes, an empty split, or malformed text files.

    Note:
        Where the square reaches outside the image the crop is zero (black, mask 0). Invisible
        keypoints are at NDC ``(0, 0)``. An image with neither a box nor a non-empty mask
        raises a :class:`ValueError` when it is loaded.

    Example:
        >>> import tempfile
        >>> from ttp.data import SyntheticCategory, write_image_collection
        >>> root = tempfile.mkdtemp()
        >>> synthetic = SyntheticCategory("val", size=2, image_size=32, progress=False)
        >>> write_image_collection(root, synthetic.batch([0, 1]), synthetic.template.keypoint_names)
        >>> data = ImageCollection(root, "all", image_size=16)
        >>> len(data), data[0]["image"].shape, data[0]["keypoints"].shape
        (2, torch.Size([3, 16, 16]), torch.Size([15, 2]))
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "all",
        *,
        image_size: int = 64,
        padding: float = 0.05,
        flip_probability: float = 0.0,
        keypoint_flip: Sequence[int] | None = None,
        masks_dir: str = "segmentations",
    ) -> None:
        check_choice(split, "split", _SPLITS)
        if isinstance(image_size, bool) or not isinstance(image_size, int):
            raise TypeError(f"image_size: expected an int, got {image_size!r}")
        if image_size < 1:
            raise ValueError(f"image_size: expected a positive int, got {image_size}")
        if not padding >= 0:
            raise ValueError(f"padding: expected a non-negative number, got {padding!r}")
        if not 0 <= flip_probability <= 1:
            raise ValueError(
                f"flip_probability: expected a number in [0, 1], got {flip_probability!r}"
            )
        root = Path(root)
        if not (root / "images").is_dir():
            raise FileNotFoundError(f"root: no images/ directory in {os.fspath(root)!r}")
        if not (root / masks_dir).is_dir():
            raise FileNotFoundError(f"masks_dir: no {masks_dir}/ directory in {os.fspath(root)!r}")
        self.root = root
        self.split = split
        self.image_size = image_size
        self.padding = float(padding)
        self.flip_probability = float(flip_probability)
        self.masks_dir = masks_dir

        images = self._image_list()
        boxes = self._boxes()
        names, keypoints = self._keypoints()
        self.keypoint_names = tuple(names)
        if keypoint_flip is None:
            keypoint_flip = keypoint_flip_from_names(names) or tuple(range(len(names)))
        if sorted(keypoint_flip) != list(range(len(names))):
            raise ValueError(
                f"keypoint_flip: expected a permutation of 0..{len(names) - 1}, "
                f"got {list(keypoint_flip)}"
            )
        self.keypoint_flip = torch.as_tensor(list(keypoint_flip), dtype=torch.int64)
        is_train = self._train_flags()
        ids = [
            i
            for i in images
            if split == "all"
            or _split_of(i, None if is_train is None else is_train.get(i)) == split
        ]
        if not ids:
            raise ValueError(f"split: no image of {os.fspath(root)!r} is in split {split!r}")
        self.image_ids = ids
        self._paths = images
        self._boxes_px = boxes
        self._keypoints_px = keypoints

    # -- the text files -----------------------------------------------------------------------

    def _image_list(self) -> dict[int, str]:
        listing = self.root / "images.txt"
        if listing.is_file():
            return {int(row[0]): row[1] for row in _read_table(listing, 2)}
        files = sorted(
            p.relative_to(self.root / "images").as_posix()
            for p in (self.root / "images").rglob("*")
            if p.suffix.lower() in _IMAGE_SUFFIXES
        )
        return {k + 1: name for k, name in enumerate(files)}

    def _boxes(self) -> dict[int, tuple[float, float, float, float]] | None:
        path = self.root / "bounding_boxes.txt"
        if not path.is_file():
            return None
        return {int(r[0]): tuple(float(v) for v in r[1:5]) for r in _read_table(path, 5)}

    def _keypoints(self) -> tuple[list[str], dict[int, np.ndarray]]:
        locs = _first_file(self.root, "parts/part_locs.txt", "part_locs.txt")
        if locs is None:
            return [], {}
        rows = _read_table(locs, 5)
        part_ids = sorted({int(r[1]) for r in rows})
        names_file = _first_file(self.root, "parts/parts.txt", "parts.txt")
        if names_file is not None:
            named = {int(r[0]): " ".join(r[1:]) for r in _read_table(names_file, 2)}
            part_ids = sorted(set(part_ids) | set(named))
        else:
            named = {}
        column = {p: k for k, p in enumerate(part_ids)}
        table: dict[int, np.ndarray] = {}
        for r in rows:
            entry = table.setdefault(int(r[0]), np.zeros((len(part_ids), 3)))
            entry[column[int(r[1])]] = (float(r[2]), float(r[3]), float(r[4]))
        return [named.get(p, f"part{p}") for p in part_ids], table

    def _train_flags(self) -> dict[int, bool] | None:
        path = self.root / "train_test_split.txt"
        if not path.is_file():
            return None
        return {int(r[0]): r[1] == "1" for r in _read_table(path, 2)}

    # -- samples ------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.image_ids)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        flip = self.flip_probability > 0 and bool(torch.rand(()) < self.flip_probability)
        return self.load(index, flip=flip)

    def load(self, index: int, *, flip: bool = False) -> dict[str, torch.Tensor]:
        """Sample ``index`` of this split, flipped or not (no randomness).

        Args:
            index: the position in this split.
            flip: mirror the sample horizontally (with the keypoint permutation).

        Returns:
            The sample dict (see the class docstring).
        """
        cv2 = require("cv2", "reading the images of an ImageCollection")

        index = as_index(index)
        if not -len(self) <= index < len(self):
            raise IndexError(f"index: {index} out of range for {len(self)} samples")
        index %= len(self)
        image_id = self.image_ids[index]
        rel = self._paths[image_id]
        image = cv2.imread(os.fspath(self.root / "images" / rel), cv2.IMREAD_COLOR)
        if image is None:
            raise FileNotFoundError(f"cannot read image {os.fspath(self.root / 'images' / rel)!r}")
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        mask_path = self.root / self.masks_dir / Path(rel).with_suffix(".png")
        mask = cv2.imread(os.fspath(mask_path), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise FileNotFoundError(f"no mask for image {image_id} at {os.fspath(mask_path)!r}")
        if mask.shape != image.shape[:2]:
            raise ValueError(
                f"mask of image {image_id}: shape {mask.shape} differs from the image's "
                f"{image.shape[:2]}"
            )
        image = image.astype(np.float32) / 255
        mask = mask.astype(np.float32) / 255
        if self._boxes_px is not None:
            x, y, w, h = self._boxes_px[image_id]
            left, top = x - 0.5, y - 0.5
        else:
            rows, cols = np.nonzero(mask > 0.5)
            if rows.size == 0:
                raise ValueError(f"image {image_id}: no bounding box and an empty mask")
            left, top = cols.min() - 0.5, rows.min() - 0.5
            w, h = cols.max() - cols.min() + 1.0, rows.max() - rows.min() + 1.0
        side = max(w, h) * (1 + 2 * self.padding)
        if not side > 0:
            raise ValueError(f"image {image_id}: empty bounding box {(w, h)}")
        # the crop's left and top edges, in the coordinates where pixel j spans [j - .5, j + .5]
        x0 = left + w / 2 - side / 2
        y0 = top + h / 2 - side / 2
        size = self.image_size
        image = _crop(image, x0, y0, side, size)
        mask = _crop(mask, x0, y0, side, size)

        def to_ndc(px: np.ndarray, origin: float) -> np.ndarray:
            return 2 * (px - origin) / side - 1

        table = self._keypoints_px.get(image_id)
        num_kp = len(self.keypoint_names)
        if table is None:
            table = np.zeros((num_kp, 3))
        keypoints = np.stack((to_ndc(table[:, 0], x0), to_ndc(table[:, 1], y0)), -1)
        visible = table[:, 2] > 0
        keypoints[~visible] = 0.0
        bbox = np.array(
            [2 * (left - x0) / side - 1, 2 * (top - y0) / side - 1,
             2 * (left + w - x0) / side - 1, 2 * (top + h - y0) / side - 1]
        )  # fmt: skip
        sample = {
            "image": torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))),
            "mask": torch.from_numpy(np.ascontiguousarray(mask)),
            "keypoints": torch.from_numpy(keypoints.astype(np.float32)).reshape(num_kp, 2),
            "keypoint_visibility": torch.from_numpy(visible).reshape(num_kp),
            "bbox": torch.from_numpy(bbox.astype(np.float32)),
            "index": torch.tensor(index),
            "image_id": torch.tensor(image_id),
            "flipped": torch.tensor(False),
        }
        return _flip_sample(sample, self.keypoint_flip) if flip else sample


def _crop(array: np.ndarray, x0: float, y0: float, side: float, size: int) -> np.ndarray:
    """The square ``[x0, x0 + side] x [y0, y0 + side]`` (pixel-edge coordinates) at size x size,
    zero outside the image; area-averaged when shrinking by a factor of two or more."""
    cv2 = require("cv2", "reading the images of an ImageCollection")

    factor = max(1, int(side / size))
    inner = size * factor
    step = side / inner
    # inverse map: output pixel q spans [x0 + q step, x0 + (q + 1) step], centre at + .5 step
    matrix = np.array([[step, 0, x0 + 0.5 * step], [0, step, y0 + 0.5 * step]])
    out = cv2.warpAffine(
        array,
        matrix,
        (inner, inner),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    if factor > 1:
        out = cv2.resize(out, (size, size), interpolation=cv2.INTER_AREA)
    return out


def _flip_sample(sample: Mapping[str, torch.Tensor], keypoint_flip: torch.Tensor) -> dict:
    """A crop sample mirrored horizontally: image and mask flipped, keypoints re-ordered."""
    out = dict(sample)
    out["image"] = sample["image"].flip(-1)
    out["mask"] = sample["mask"].flip(-1)
    keypoints = sample["keypoints"][keypoint_flip]
    out["keypoints"] = keypoints * keypoints.new_tensor((-1.0, 1.0))
    out["keypoint_visibility"] = sample["keypoint_visibility"][keypoint_flip]
    x_min, y_min, x_max, y_max = sample["bbox"].unbind(-1)
    out["bbox"] = torch.stack((-x_max, y_min, -x_min, y_max), -1)
    out["flipped"] = ~sample["flipped"] if "flipped" in sample else torch.tensor(True)
    return out


def write_image_collection(
    root: str | os.PathLike,
    samples: Mapping[str, torch.Tensor],
    keypoint_names: Sequence[str] | None = None,
    *,
    first_id: int = 1,
) -> None:
    """Write a batch of samples as an image collection in the CUB layout of this module.

    Writes ``images/<id>.png``, ``segmentations/<id>.png``, ``images.txt``,
    ``bounding_boxes.txt`` and, with keypoints, ``parts/parts.txt`` and
    ``parts/part_locs.txt``, appending to the text files when they exist (pass ``first_id``
    past the ids already written). NDC coordinates are converted to the pixel coordinates of the
    module docstring, so :class:`ImageCollection` reads the same geometry back.

    Args:
        root: the collection directory (created if missing).
        samples: a batch dict with ``"image"`` (B, 3, H, W) in [0, 1], ``"mask"`` (B, H, W) in
            [0, 1], and optionally ``"keypoints"`` (B, P, 2) NDC with ``"keypoint_visibility"``
            (B, P), and ``"bbox"`` (B, 4) NDC (the mask's box when absent), e.g.
            :meth:`SyntheticCategory.batch <ttp.data.SyntheticCategory.batch>`.
        keypoint_names: the P keypoint names for ``parts.txt`` (``part1`` ... by default).
        first_id: the image id of the first sample.

    Raises:
        ShapeError: tensors of the wrong or disagreeing shapes.
        ValueError: keypoint names of the wrong length.
    """
    cv2 = require("cv2", "write_image_collection")

    sizes = check_tensor(samples["image"], "samples['image']", ("B", 3, "H", "W"))
    check_tensor(samples["mask"], "samples['mask']", ("B", "H", "W"), sizes=sizes)
    has_kp = "keypoints" in samples
    if has_kp:
        check_tensor(samples["keypoints"], "samples['keypoints']", ("B", "P", 2), sizes=sizes)
        vis = samples["keypoint_visibility"]
        if tuple(vis.shape) != (sizes["B"], sizes["P"]):
            raise ShapeError(
                f"samples['keypoint_visibility']: expected shape (B, P) with B={sizes['B']}, "
                f"P={sizes['P']}, got {tuple(vis.shape)}"
            )
        names = keypoint_names or [f"part{k + 1}" for k in range(sizes["P"])]
        if len(names) != sizes["P"]:
            raise ValueError(f"keypoint_names: expected {sizes['P']} names, got {len(names)}")
    if "bbox" in samples:
        check_tensor(samples["bbox"], "samples['bbox']", ("B", 4), sizes=sizes)
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "segmentations").mkdir(parents=True, exist_ok=True)
    height, width = sizes["H"], sizes["W"]
    images = (samples["image"].detach().cpu().clamp(0, 1) * 255).round().to(torch.uint8)
    masks = (samples["mask"].detach().cpu().float().clamp(0, 1) * 255).round().to(torch.uint8)
    lines: dict[str, list[str]] = {"images.txt": [], "bounding_boxes.txt": [], "part_locs": []}
    for b in range(sizes["B"]):
        image_id = first_id + b
        name = f"{image_id:06d}.png"
        rgb = images[b].permute(1, 2, 0).numpy()
        cv2.imwrite(os.fspath(root / "images" / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(os.fspath(root / "segmentations" / name), masks[b].numpy())
        lines["images.txt"].append(f"{image_id} {name}")
        if "bbox" in samples:
            x_min, y_min, x_max, y_max = samples["bbox"][b].tolist()
            left, top = (x_min + 1) * width / 2, (y_min + 1) * height / 2  # edge - .5 + .5
            w, h = (x_max - x_min) * width / 2, (y_max - y_min) * height / 2
        else:
            rows, cols = torch.nonzero(masks[b] > 127, as_tuple=True)
            if rows.numel() == 0:
                raise ValueError(f"samples['mask']: sample {b} is empty and has no bbox")
            left, top = float(cols.min()), float(rows.min())
            w, h = float(cols.max() - cols.min() + 1), float(rows.max() - rows.min() + 1)
        # (left, top) is the centre of the box's first pixel: its edge plus half a pixel
        lines["bounding_boxes.txt"].append(f"{image_id} {left:.6f} {top:.6f} {w:.6f} {h:.6f}")
        if has_kp:
            kp = samples["keypoints"][b].detach().cpu().double()
            px = (kp[:, 0] + 1) * width / 2 - 0.5
            py = (kp[:, 1] + 1) * height / 2 - 0.5
            for k in range(sizes["P"]):
                seen = bool(samples["keypoint_visibility"][b, k])
                x, y = (float(px[k]), float(py[k])) if seen else (0.0, 0.0)
                lines["part_locs"].append(f"{image_id} {k + 1} {x:.6f} {y:.6f} {int(seen)}")
    files = {"images.txt": root / "images.txt", "bounding_boxes.txt": root / "bounding_boxes.txt"}
    if has_kp:
        (root / "parts").mkdir(exist_ok=True)
        files["part_locs"] = root / "parts" / "part_locs.txt"
        with open(root / "parts" / "parts.txt", "w") as fh:
            fh.writelines(f"{k + 1} {n}\n" for k, n in enumerate(names))
    for key, path in files.items():
        with open(path, "a") as fh:
            fh.writelines(line + "\n" for line in lines[key])
