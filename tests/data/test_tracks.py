"""NR-SfM tracks: the real Akhter et al. sequences, round trips, and corrupt files named."""

from __future__ import annotations

import numpy as np
import pytest
from builders import shared_data_dir

from ttp.data import load_tracks

NRSFM = shared_data_dir() / "nrsfm"


@pytest.mark.skipif(not (NRSFM / "stretch.mat").is_file(), reason="no NR-SfM sequences")
def test_a_real_sequence():
    tracks = load_tracks(NRSFM / "stretch.mat")
    assert tracks.W.shape == (2 * tracks.num_frames, tracks.num_points)
    assert tracks.S is not None and tracks.S.shape == (3 * tracks.num_frames, tracks.num_points)
    assert tracks.W.dtype == np.float64 and np.isfinite(tracks.S).all()


def test_npz_round_trip_and_missing_ground_truth(tmp_path):
    W = np.arange(24.0).reshape(4, 6)
    W[1, 2] = np.nan
    S = np.ones((6, 6))
    np.savez(tmp_path / "a.npz", W=W, S=S)
    np.savez(tmp_path / "b.npz", W=W)
    a, b = load_tracks(tmp_path / "a.npz"), load_tracks(tmp_path / "b.npz")
    np.testing.assert_array_equal(a.W, W)
    np.testing.assert_array_equal(a.S, S)
    assert b.S is None and (a.num_frames, a.num_points) == (2, 6)


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("tracks.txt", b"W", "expected a .mat, .npz, .npy, .csv"),
        ("bad.csv", b"frame,point,x,y\n0,1,2\n", "bad.csv:2: expected 4 columns"),
        ("words.csv", b"frame,point,x,y\n0,1,a,b\n", "words.csv:2: expected integer frame"),
        ("frac.csv", b"frame,point,x,y\n0,1.7,1,2\n", "frac.csv:2: expected integer frame"),
        ("inf.csv", b"frame,point,x,y\n0,1,1,2\ninf,1,1,2\n", "inf.csv:3: expected integer"),
        ("twice.csv", b"0,1,1,2\n0,1,3,4\n", "twice.csv:2: frame 0, point 1 given twice"),
        ("binary.csv", b"\xff\xfe\x00garbage", "binary.csv: not a readable CSV"),
        ("text.npz", None, "text.npz: expected W of numbers"),
        ("empty.csv", b"frame,point,x,y\n", "no observations"),
        ("garbage.npy", b"not numpy", "not a readable .npy"),
        ("garbage.npz", b"not a zip", "not a .npz archive"),
        ("garbage.mat", b"MATLAB 5.0 MAT-file garbage", "not a readable .mat"),
    ],
)
def test_bad_files_are_named(tmp_path, name, content, message):
    if content is None:  # an array of strings
        np.savez(tmp_path / name, W=np.array([["a", "b"], ["c", "d"]]))
    else:
        (tmp_path / name).write_bytes(content)
    with pytest.raises(ValueError, match=message) as error:
        load_tracks(tmp_path / name)
    assert name in str(error.value)


def test_bad_layouts(tmp_path):
    np.savez(tmp_path / "odd.npz", W=np.zeros((3, 4)))
    np.savez(tmp_path / "s.npz", W=np.zeros((4, 4)), S=np.zeros((5, 4)))
    np.savez(tmp_path / "none.npz", X=np.zeros((4, 4)))
    np.savez(tmp_path / "full.npz", W=np.zeros((4, 4)))
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes((tmp_path / "full.npz").read_bytes()[:100])
    for name, message in (
        ("odd.npz", "W of shape"), ("s.npz", "S of shape"), ("none.npz", "no field W"),
        ("truncated.npz", "truncated.npz"),
    ):  # fmt: skip
        with pytest.raises(ValueError, match=message):
            load_tracks(tmp_path / name)
    with pytest.raises(FileNotFoundError, match=r"absent\.mat"):
        load_tracks(tmp_path / "absent.mat")


def test_point_row_layouts_and_csv_agree(tmp_path):
    """The same tracks as a (2F, P) matrix, an (F, P, 2) array (.npz and .npy) and CSV rows
    (in any order, one observation left out) read back to one W; S likewise."""
    g = np.random.default_rng(0)
    points2d, shapes = g.normal(size=(3, 4, 2)), g.normal(size=(3, 4, 3))
    points2d[1, 2] = np.nan
    W = points2d.transpose(0, 2, 1).reshape(6, 4)
    np.savez(tmp_path / "rows.npz", W=points2d, S=shapes)
    np.save(tmp_path / "rows.npy", points2d)
    lines = [
        f"{f},{p},{float(points2d[f, p, 0])!r},{float(points2d[f, p, 1])!r}"
        for f in range(3)
        for p in range(4)
    ]
    del lines[1 * 4 + 2]  # frame 1, point 2: missing
    lines[0] = lines[0].replace("0,0,", "0.0,0,", 1)  # an integral label written as a float
    (tmp_path / "rows.csv").write_text("frame,point,x,y\n" + "\n".join(reversed(lines)) + "\n")
    for name in ("rows.npz", "rows.npy", "rows.csv"):
        tracks = load_tracks(tmp_path / name)
        np.testing.assert_array_equal(tracks.W, W)
        np.testing.assert_array_equal(tracks.points2d(), points2d)
    np.testing.assert_array_equal(load_tracks(tmp_path / "rows.npz").shapes(), shapes)
    assert load_tracks(tmp_path / "rows.npy").shapes() is None
