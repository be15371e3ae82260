"""Tests for ``ttp.data.collection``: a CUB-layout collection written from synthetic renders
(there are no CUB images here) and read back: crop, resize, flip and keypoint consistency.

References: the synthetic ground truth (the rendered mask and the keypoints projected on it), an
identity crop that must reproduce the written image exactly, the same object placed on a larger
non-square canvas (the crop must not change), and the flip permutation of the CUB parts.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ttp.data import ImageCollection, SyntheticCategory, write_image_collection
from ttp.data.collection import _flip_sample
from ttp.data.cub import CUB_KEYPOINT_FLIP
from ttp.geometry import ShapeError

SIZE = 48
N = 6


@pytest.fixture(scope="module")
def source() -> tuple[dict[str, torch.Tensor], tuple[str, ...]]:
    data = SyntheticCategory("test", size=N, image_size=SIZE, progress=False)
    return data.batch(range(N)), data.template.keypoint_names


@pytest.fixture(scope="module")
def root(tmp_path_factory, source):
    path = tmp_path_factory.mktemp("collection")
    write_image_collection(path, source[0], source[1])
    return path


def pixel_values(mask: torch.Tensor, points: torch.Tensor, radius: int = 0) -> torch.Tensor:
    """Mask (S, S) values, dilated by ``radius`` pixels, at NDC ``points`` (P, 2)."""
    size = mask.shape[-1]
    if radius:
        mask = F.max_pool2d(mask[None, None], 2 * radius + 1, stride=1, padding=radius)[0, 0]
    pixel = ((points + 1) * size / 2).floor().long().clamp(0, size - 1)
    return mask[pixel[:, 1], pixel[:, 0]]


def test_layout_written(root):
    for name in ("images.txt", "bounding_boxes.txt", "parts/parts.txt", "parts/part_locs.txt"):
        assert (root / name).is_file(), name
    assert len(list((root / "images").iterdir())) == N
    assert len(list((root / "segmentations").iterdir())) == N
    assert len((root / "parts" / "part_locs.txt").read_text().splitlines()) == N * 15


def test_sample_keys_shapes_dtypes(root):
    data = ImageCollection(root, image_size=32)
    sample = data[2]
    expected = {
        "image": ((3, 32, 32), torch.float32),
        "mask": ((32, 32), torch.float32),
        "keypoints": ((15, 2), torch.float32),
        "keypoint_visibility": ((15,), torch.bool),
        "bbox": ((4,), torch.float32),
        "index": ((), torch.int64),
        "image_id": ((), torch.int64),
        "flipped": ((), torch.bool),
    }
    assert set(sample) == set(expected)
    for key, (shape, dtype) in expected.items():
        assert sample[key].shape == shape and sample[key].dtype == dtype, key
    assert int(sample["image_id"]) == 3 and not bool(sample["flipped"])
    assert data.keypoint_names[6] == "left_eye"
    assert tuple(data.keypoint_flip.tolist()) == CUB_KEYPOINT_FLIP
    assert sample["image"].min() >= 0 and sample["image"].max() <= 1


def test_identity_crop_reproduces_the_image(tmp_path, source):
    """A box covering the whole image, no padding, same size: the crop is the image itself."""
    batch, names = source
    whole = dict(batch, bbox=torch.tensor([-1.0, -1.0, 1.0, 1.0]).expand(N, 4))
    write_image_collection(tmp_path, whole, names)
    data = ImageCollection(tmp_path, image_size=SIZE, padding=0.0)
    for i in range(N):
        sample = data[i]
        assert torch.allclose(sample["image"], batch["image"][i], atol=1e-6)
        assert torch.equal(sample["mask"], batch["mask"][i])
        visible = batch["keypoint_visibility"][i]
        assert torch.equal(sample["keypoint_visibility"], visible)
        assert torch.allclose(
            sample["keypoints"][visible], batch["keypoints"][i][visible], atol=1e-5
        )
        assert torch.allclose(sample["bbox"], torch.tensor([-1.0, -1.0, 1.0, 1.0]), atol=1e-6)
        assert torch.equal(sample["keypoints"][~visible], torch.zeros(int((~visible).sum()), 2))


def test_crop_is_square_around_the_box(root, source):
    batch = source[0]
    padding = 0.1
    data = ImageCollection(root, image_size=32, padding=padding)
    for i in range(N):
        sample = data[i]
        x0, y0, x1, y1 = sample["bbox"].tolist()
        # centred, the longer side spans 1 / (1 + 2 p) of the crop
        assert (x0 + x1) / 2 == pytest.approx(0.0, abs=1e-5)
        assert (y0 + y1) / 2 == pytest.approx(0.0, abs=1e-5)
        assert max(x1 - x0, y1 - y0) == pytest.approx(2 / (1 + 2 * padding), abs=1e-5)
        # the source box maps affinely to the crop box; so do the keypoints
        sx0, sy0, sx1, _ = batch["bbox"][i].tolist()
        scale = (x1 - x0) / (sx1 - sx0)
        visible = sample["keypoint_visibility"]
        expected = (batch["keypoints"][i] - torch.tensor([sx0, sy0])) * scale + torch.tensor(
            [x0, y0]
        )
        assert torch.allclose(sample["keypoints"][visible], expected[visible], atol=1e-4)


def test_crop_keeps_keypoints_on_the_mask(root):
    data = ImageCollection(root, image_size=64, padding=0.05)
    for i in range(N):
        sample = data[i]
        visible = sample["keypoint_visibility"]
        on_mask = pixel_values(sample["mask"], sample["keypoints"][visible], radius=3)
        assert bool((on_mask > 0).all())
        assert bool((sample["mask"] > 0.5).any())


def test_crop_on_a_larger_non_square_canvas(tmp_path, root, source):
    """The same object shifted on a 64 x 96 canvas gives the same crop."""
    batch, names = source
    height, width, top, left = 64, 96, 7, 30
    image = torch.zeros(N, 3, height, width)
    image[:, :, top : top + SIZE, left : left + SIZE] = batch["image"]
    mask = torch.zeros(N, height, width)
    mask[:, top : top + SIZE, left : left + SIZE] = batch["mask"]

    def move(points: torch.Tensor) -> torch.Tensor:  # NDC of the 48 x 48 image -> the canvas
        px = (points + 1) * SIZE / 2 + torch.tensor([left, top])
        return px / torch.tensor([width, height]) * 2 - 1

    bbox = torch.cat((move(batch["bbox"][:, :2]), move(batch["bbox"][:, 2:])), -1)
    canvas = dict(batch, image=image, mask=mask, keypoints=move(batch["keypoints"]), bbox=bbox)
    write_image_collection(tmp_path, canvas, names)
    moved = ImageCollection(tmp_path, image_size=32, padding=0.2)
    original = ImageCollection(root, image_size=32, padding=0.2)
    for i in range(N):
        a, b = moved[i], original[i]
        assert (a["image"] - b["image"]).abs().max() < 1e-4
        assert (a["mask"] - b["mask"]).abs().max() < 1e-4
        assert torch.allclose(a["keypoints"], b["keypoints"], atol=1e-4)
        assert torch.allclose(a["bbox"], b["bbox"], atol=1e-4)


def test_shrinking_averages_pixels(tmp_path):
    """A 1-pixel checkerboard shrunk by 4 is flat grey (area averaging, no aliasing)."""
    board = ((torch.arange(64)[:, None] + torch.arange(64)[None]) % 2).float()
    samples = {"image": board.expand(1, 3, 64, 64), "mask": torch.ones(1, 64, 64)}
    write_image_collection(tmp_path, samples)
    sample = ImageCollection(tmp_path, image_size=16, padding=0.0)[0]
    assert torch.allclose(sample["image"], torch.full((3, 16, 16), 0.5), atol=0.01)
    assert sample["keypoints"].shape == (0, 2)


# ---------------------------------------------------------------------------------------------
# flips


def test_flip_is_the_mirrored_sample(root):
    data = ImageCollection(root, image_size=32)
    flip = torch.tensor(CUB_KEYPOINT_FLIP)
    for i in range(N):
        plain, flipped = data.load(i), data.load(i, flip=True)
        assert bool(flipped["flipped"])
        assert torch.equal(flipped["image"], plain["image"].flip(-1))
        assert torch.equal(flipped["mask"], plain["mask"].flip(-1))
        expected = plain["keypoints"][flip] * torch.tensor([-1.0, 1.0])
        assert torch.equal(flipped["keypoints"], expected)
        assert torch.equal(flipped["keypoint_visibility"], plain["keypoint_visibility"][flip])
        x0, y0, x1, y1 = plain["bbox"]
        assert torch.equal(flipped["bbox"], torch.stack((-x1, y0, -x0, y1)))
        # a flipped left eye is where the right eye was, mirrored, and still on the mask
        visible = flipped["keypoint_visibility"]
        on_mask = pixel_values(flipped["mask"], flipped["keypoints"][visible], radius=3)
        assert bool((on_mask > 0).all())
        again = _flip_sample(flipped, data.keypoint_flip)
        for key in plain:
            assert torch.equal(again[key], plain[key]), key


def test_flip_probability(root):
    torch.manual_seed(0)
    data = ImageCollection(root, image_size=16, flip_probability=1.0)
    assert all(bool(data[i]["flipped"]) for i in range(N))
    assert not any(bool(ImageCollection(root, image_size=16)[i]["flipped"]) for i in range(N))
    half = ImageCollection(root, image_size=16, flip_probability=0.5)
    flags = [bool(half[i % N]["flipped"]) for i in range(40)]
    assert 5 < sum(flags) < 35


def test_explicit_keypoint_flip(root):
    data = ImageCollection(root, image_size=16, keypoint_flip=range(15))
    assert data.keypoint_flip.tolist() == list(range(15))


# ---------------------------------------------------------------------------------------------
# splits and layouts


def test_hash_splits_disjoint_and_complete(tmp_path, source):
    batch, names = source
    for start in range(0, 60, N):  # 60 images
        write_image_collection(tmp_path, batch, names, first_id=start + 1)
    ids = {
        split: set(ImageCollection(tmp_path, split).image_ids) for split in ("train", "val", "test")
    }
    assert set.union(*ids.values()) == set(range(1, 61))
    assert sum(len(v) for v in ids.values()) == 60
    assert len(ids["train"]) > len(ids["val"]) and len(ids["train"]) > len(ids["test"])
    assert ids == {s: set(ImageCollection(tmp_path, s).image_ids) for s in ids}  # deterministic


def test_train_test_split_file(tmp_path, source):
    batch, names = source
    for start in range(0, 24, N):
        write_image_collection(tmp_path, batch, names, first_id=start + 1)
    (tmp_path / "train_test_split.txt").write_text(
        "".join(f"{i} {int(i % 3 != 0)}\n" for i in range(1, 25))
    )
    train = ImageCollection(tmp_path, "train").image_ids
    assert train == [i for i in range(1, 25) if i % 3 != 0]
    val, test = (
        ImageCollection(tmp_path, "val").image_ids,
        ImageCollection(tmp_path, "test").image_ids,
    )
    assert sorted(val + test) == [3, 6, 9, 12, 15, 18, 21, 24] and not set(val) & set(test)


def test_minimal_layout_bbox_from_mask(tmp_path, source):
    """No images.txt, no box file, no keypoints: files in sorted order, boxes from the masks."""
    batch = source[0]
    (tmp_path / "images").mkdir()
    (tmp_path / "segmentations").mkdir()
    for i in range(3):
        rgb = (batch["image"][i].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        cv2.imwrite(str(tmp_path / "images" / f"b{i}.jpg"), rgb[..., ::-1])
        cv2.imwrite(str(tmp_path / "segmentations" / f"b{i}.png"), batch["mask"][i].numpy() * 255)
    data = ImageCollection(tmp_path, image_size=32, padding=0.0)
    assert len(data) == 3 and data.keypoint_names == ()
    sample = data[1]
    assert sample["keypoints"].shape == (0, 2) and sample["keypoint_visibility"].shape == (0,)
    # the mask's tight box fills the crop along its longer side
    rows, cols = torch.nonzero(sample["mask"] > 0.5, as_tuple=True)
    extent = max(int(rows.max() - rows.min()), int(cols.max() - cols.min())) + 1
    assert extent >= 30
    loader = torch.utils.data.DataLoader(data, batch_size=3)
    assert next(iter(loader))["image"].shape == (3, 3, 32, 32)


# ---------------------------------------------------------------------------------------------
# errors


def test_collection_errors(tmp_path, root):
    with pytest.raises(FileNotFoundError, match="images"):
        ImageCollection(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="masks_dir"):
        ImageCollection(root, masks_dir="masks")
    with pytest.raises(ValueError, match="split: expected one of 'train', 'val', 'test', 'all'"):
        ImageCollection(root, "dev")
    with pytest.raises(ValueError, match="padding"):
        ImageCollection(root, padding=-0.1)
    with pytest.raises(ValueError, match="flip_probability"):
        ImageCollection(root, flip_probability=2.0)
    with pytest.raises(ValueError, match="image_size"):
        ImageCollection(root, image_size=0)
    with pytest.raises(TypeError, match="image_size"):
        ImageCollection(root, image_size=3.5)
    with pytest.raises(ValueError, match="keypoint_flip"):
        ImageCollection(root, keypoint_flip=[0] * 15)
    data = ImageCollection(root)
    with pytest.raises(IndexError, match="index"):
        data[N]
    with pytest.raises(TypeError, match="index"):
        data["0"]


def test_missing_or_mismatched_mask(tmp_path, source):
    batch, names = source
    write_image_collection(tmp_path, {k: v[:2] for k, v in batch.items()}, names)
    cv2.imwrite(str(tmp_path / "segmentations" / "000002.png"), np.zeros((5, 5), np.uint8))
    (tmp_path / "segmentations" / "000001.png").unlink()
    data = ImageCollection(tmp_path)
    with pytest.raises(FileNotFoundError, match="no mask for image 1"):
        data[0]
    with pytest.raises(ValueError, match="mask of image 2"):
        data[1]


def test_write_errors(tmp_path, source):
    batch, names = source
    with pytest.raises(ShapeError, match="samples\\['image'\\]"):
        write_image_collection(tmp_path, dict(batch, image=batch["image"][:, :2]))
    with pytest.raises(ShapeError, match="samples\\['mask'\\]"):
        write_image_collection(tmp_path, dict(batch, mask=batch["mask"][:, :5]))
    with pytest.raises(ShapeError, match="keypoint_visibility"):
        write_image_collection(
            tmp_path, dict(batch, keypoint_visibility=batch["keypoint_visibility"][:, :3])
        )
    with pytest.raises(ValueError, match="keypoint_names"):
        write_image_collection(tmp_path, batch, names[:3])
