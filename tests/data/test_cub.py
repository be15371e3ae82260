"""The CUB keypoint parser against the real annotations and hand-written files, and its bad
inputs; the split, box normalisation and flips."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from builders import shared_data_dir

from ttp.data import (
    CUB_KEYPOINT_FLIP,
    cub_split,
    flip_keypoints,
    keypoint_flip_from_names,
    load_cub_keypoints,
    normalize_by_box,
    synthetic_cub_keypoints,
)

CUB = shared_data_dir() / "cub"
PART_NAMES = (
    "back", "beak", "belly", "breast", "crown", "forehead", "left eye", "left leg",
    "left wing", "nape", "right eye", "right leg", "right wing", "tail", "throat",
)  # fmt: skip


def write_cub(root, data, *, order=None) -> None:
    """Write ``data`` (CUBKeypoints) in CUB's text layout, rows in ``order`` (default as is)."""
    n, p = data.visible.shape
    ids = np.arange(n) if order is None else np.asarray(order)
    points = data.points.tolist()
    lines = [
        f"{i + 1} {k + 1} {points[i][k][0]!r} {points[i][k][1]!r} {int(data.visible[i, k])}"
        for i in ids
        for k in range(p)
    ]
    (root / "part_locs.txt").write_text("\n".join(lines) + "\n")
    boxes = [f"{i + 1} " + " ".join(repr(float(x)) for x in data.box[i]) for i in ids]
    (root / "bounding_boxes.txt").write_text("\n".join(boxes) + "\n")
    labels = [f"{i + 1} {int(data.classes[i])}" for i in ids]
    (root / "image_class_labels.txt").write_text("\n".join(labels) + "\n")
    (root / "parts.txt").write_text(
        "".join(f"{k + 1} {name}\n" for k, name in enumerate(PART_NAMES))
    )


@pytest.fixture
def small(tmp_path):
    data = synthetic_cub_keypoints(0, images=12)
    write_cub(tmp_path, data, order=np.random.default_rng(0).permutation(12))
    return tmp_path, data


def test_round_trip_in_image_id_order(small):
    root, data = small
    loaded = load_cub_keypoints(root)
    assert len(loaded) == 12 and loaded.names == PART_NAMES
    np.testing.assert_array_equal(loaded.points, data.points)
    np.testing.assert_array_equal(loaded.visible, data.visible)
    np.testing.assert_array_equal(loaded.box, data.box)
    np.testing.assert_array_equal(loaded.classes, data.classes)
    assert loaded.flip == CUB_KEYPOINT_FLIP and loaded.sfm_shape is None


@pytest.mark.skipif(not (CUB / "part_locs.txt").is_file(), reason="no CUB annotations")
def test_the_real_annotations():
    data = load_cub_keypoints(CUB)
    assert data.points.shape == (11788, 15, 2) and data.box.shape == (11788, 4)
    assert set(np.unique(data.visible)) == {0.0, 1.0}
    assert data.classes.min() == 1 and data.classes.max() == 200
    assert data.flip == CUB_KEYPOINT_FLIP == keypoint_flip_from_names(PART_NAMES)
    assert data.names == PART_NAMES
    assert data.sfm_shape is not None and data.sfm_shape.shape == (15, 3)
    # the first image of CUB (a Black-footed Albatross): box and its visible parts inside it
    x, y, w, h = data.box[0]
    seen = data.visible[0] > 0
    inside = data.points[0, seen]
    assert ((inside >= [x - 1, y - 1]) & (inside <= [x + w + 1, y + h + 1])).all()


@pytest.mark.parametrize(
    ("file", "text", "message"),
    [
        ("part_locs.txt", "1 1 2.0 3.0\n", "expected 5 columns"),
        ("part_locs.txt", "1 1 a b 1\n", "not a table of numbers"),
        ("part_locs.txt", "1 1 2.0 3.0 1\n", "expected 15 parts for each image id"),
        ("bounding_boxes.txt", "1 0 0 10 10\n", "one row for each image id"),
        ("image_class_labels.txt", "1 1 1\n", "expected 2 columns"),
        ("parts.txt", "1 back\n2 beak\n", "do not pair left with right"),
        ("parts.txt", "1\n", "expected '<part_id> <name>'"),
    ],
)
def test_corrupt_files_name_the_file(small, file, text, message):
    root, _ = small
    (root / file).write_text(text)
    with pytest.raises(ValueError, match=message) as error:
        load_cub_keypoints(root)
    assert file in str(error.value)


@pytest.mark.parametrize("file", ["part_locs.txt", "bounding_boxes.txt", "parts.txt"])
def test_missing_file_is_named(small, file):
    root, _ = small
    (root / file).unlink()
    with pytest.raises(FileNotFoundError, match=file):
        load_cub_keypoints(root)


def test_cub_split_halves_every_class():
    classes = np.repeat(np.arange(1, 8), np.arange(3, 10))
    test = cub_split(classes)
    for c in range(1, 8):
        members = test[classes == c]
        assert members.sum() == len(members) // 2  # train, test, train, ...
        assert not members[0]


def test_normalize_by_box_maps_the_box_to_its_frame():
    box = np.array([[10.0, 20.0, 40.0, 20.0]])  # x, y, w, h: centre (30, 30), size 40
    corners = np.array([[[10.0, 20.0], [50.0, 40.0], [30.0, 30.0]]])
    u = normalize_by_box(corners, np.array([[1.0, 1.0, 0.0]]), box)
    torch.testing.assert_close(
        u, torch.tensor([[[-1.0, -0.5], [1.0, 0.5], [0.0, 0.0]]], dtype=torch.float64)
    )


def test_flip_keypoints_is_an_involution_and_mirrors():
    g = torch.Generator().manual_seed(0)
    u = torch.rand(4, 15, 2, generator=g, dtype=torch.float64)
    v = (torch.rand(4, 15, generator=g) > 0.3).double()
    once = flip_keypoints(u, v, CUB_KEYPOINT_FLIP)
    twice = flip_keypoints(*once, CUB_KEYPOINT_FLIP)
    torch.testing.assert_close(twice[0], u)
    torch.testing.assert_close(twice[1], v)
    left_eye, right_eye = PART_NAMES.index("left eye"), PART_NAMES.index("right eye")
    torch.testing.assert_close(once[0][:, left_eye, 0], -u[:, right_eye, 0])


def test_synthetic_keypoints_are_flip_symmetric():
    data = synthetic_cub_keypoints(1, images=50)
    shape = data.true_shape
    mirrored = shape[list(CUB_KEYPOINT_FLIP)] * np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(mirrored, shape, atol=1e-12)
    assert (data.visible.sum(1) >= 6).all()
    assert (data.points[data.visible == 0] == 0).all()
