"""2D point tracks for non-rigid structure from motion, as users have them.

The benchmark layout is ``W`` (2F x P, frame ``f`` is rows ``2f, 2f + 1``; NaN for a missing
entry) and optionally the ground truth ``S`` (3F x P, frame ``f`` is rows ``3f .. 3f + 2``), in
a ``.mat`` file (the sequences of Akhter et al.) or a ``.npz`` archive. The point-row layout of
the rest of the library, ``W`` of shape (F, P, 2) (and ``S`` (F, P, 3)), is read as well, from
``.npz``, ``.npy`` (the array is ``W``) or ``.csv`` (one row per observation:
``frame,point,x,y``; an observation not listed, or with an empty or NaN coordinate, is missing;
frames and points are numbered in the order of their sorted distinct labels, so a label that
has no row at all is not a frame or point of the result).
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Tracks", "load_tracks"]


@dataclass(frozen=True)
class Tracks:
    """A sequence of 2D tracks and its ground truth, in the benchmark's layout.

    Attributes:
        W: (2F, P) float64 tracks; NaN marks a missing entry.
        S: (3F, P) float64 ground-truth shapes, or None.
    """

    W: np.ndarray
    S: np.ndarray | None = None

    def points2d(self) -> np.ndarray:
        """(F, P, 2) the tracks as point rows (NaN where missing)."""
        return self.W.reshape(self.num_frames, 2, self.num_points).transpose(0, 2, 1)

    def shapes(self) -> np.ndarray | None:
        """(F, P, 3) the ground truth as point rows, or None."""
        if self.S is None:
            return None
        return self.S.reshape(self.num_frames, 3, self.num_points).transpose(0, 2, 1)

    @property
    def num_frames(self) -> int:
        return self.W.shape[0] // 2

    @property
    def num_points(self) -> int:
        return self.W.shape[1]


SUFFIXES = (".mat", ".npz", ".npy", ".csv")


def _label(cell: str) -> int:
    """A frame or point label: an integer, written as one ("3") or as a float ("3.0")."""
    value = float(cell)
    if not value.is_integer():  # 1.7, inf and nan are not labels
        raise ValueError(cell)
    return int(value)


def _read_csv(path: Path) -> np.ndarray:
    """(2F, P) W from ``frame,point,x,y`` rows (a header row allowed); frames and points are
    numbered by their sorted distinct labels."""
    import csv

    rows, seen = [], set()
    try:
        with path.open(newline="") as handle:
            lines = list(enumerate(csv.reader(handle), 1))
    except (UnicodeDecodeError, csv.Error) as error:
        raise ValueError(f"{path}: not a readable CSV file ({error})") from None
    for number, row in lines:
        if not row or all(not cell.strip() for cell in row):
            continue
        if len(row) != 4:
            raise ValueError(f"{path}:{number}: expected 4 columns frame,point,x,y")
        try:
            frame, point = _label(row[0]), _label(row[1])
            x, y = (float(c) if c.strip() else np.nan for c in row[2:])
        except ValueError:
            if rows or number > 1:
                raise ValueError(
                    f"{path}:{number}: expected integer frame and point labels and numbers "
                    f"x, y, got {row}"
                ) from None
            continue  # the header
        if (frame, point) in seen:
            raise ValueError(f"{path}:{number}: frame {frame}, point {point} given twice")
        seen.add((frame, point))
        rows.append((frame, point, x, y))
    if not rows:
        raise ValueError(f"{path}: no observations (rows frame,point,x,y)")
    table = np.asarray(rows, dtype=np.float64)
    frames, f_index = np.unique(table[:, 0].astype(np.int64), return_inverse=True)
    points, p_index = np.unique(table[:, 1].astype(np.int64), return_inverse=True)
    W = np.full((len(frames), 2, len(points)), np.nan)
    W[f_index, 0, p_index] = table[:, 2]
    W[f_index, 1, p_index] = table[:, 3]
    return W.reshape(2 * len(frames), len(points))


def _as_matrix(array: np.ndarray, dim: int, name: str, path: Path) -> np.ndarray:
    """The (dim F, P) benchmark layout of a (dim F, P) or (F, P, dim) array."""
    try:
        array = np.asarray(array, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: expected {name} of numbers ({error})") from None
    if array.ndim == 3 and array.shape[2] == dim:
        return array.transpose(0, 2, 1).reshape(dim * array.shape[0], array.shape[1])
    if array.ndim == 2 and array.shape[0] % dim == 0:
        return array
    raise ValueError(
        f"{path}: expected {name} of shape ({dim}F, P) or (F, P, {dim}), got {array.shape}"
    )


def load_tracks(path: str | os.PathLike) -> Tracks:
    """Read ``W`` and, when present, ``S`` from a ``.mat``, ``.npz``, ``.npy`` or ``.csv`` file.

    ``W`` may be (2F, P) or (F, P, 2) and ``S`` (3F, P) or (F, P, 3) (see the module
    docstring for the layouts and the CSV columns).

    Args:
        path: the file.

    Returns:
        :class:`Tracks`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: another suffix, a file that cannot be read (corrupt or truncated), no
            ``W``, or arrays of the wrong layout; the message names the file.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "tracks.npz"
        >>> np.savez(path, W=np.zeros((4, 5)))
        >>> tracks = load_tracks(path)
        >>> tracks.num_frames, tracks.num_points, tracks.S is None
        (2, 5, True)
    """
    path = Path(path)
    if path.suffix not in SUFFIXES:
        raise ValueError(f"{path}: expected a {', '.join(SUFFIXES)} file")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    if path.suffix == ".npz" and not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a .npz archive (not a zip file)")
    if path.suffix == ".csv":
        return Tracks(_read_csv(path))
    try:
        if path.suffix == ".npy":
            fields = {"W": np.load(path, allow_pickle=False)}
        elif path.suffix == ".npz":
            with np.load(path) as data:
                fields = {k: data[k] for k in data.files}
        else:
            import scipy.io

            fields = scipy.io.loadmat(path)
    except Exception as error:  # numpy, zipfile and scipy raise many kinds on a corrupt file
        raise ValueError(f"{path}: not a readable {path.suffix} file ({error})") from None
    if "W" not in fields:
        raise ValueError(f"{path}: no field W (2F x P tracks)")
    W = _as_matrix(fields["W"], 2, "W", path)
    S = _as_matrix(fields["S"], 3, "S", path) if "S" in fields else None
    if S is not None and S.shape != (3 * (W.shape[0] // 2), W.shape[1]):
        raise ValueError(
            f"{path}: expected S of shape (3F, P) = {(3 * (W.shape[0] // 2), W.shape[1])} "
            f"for W of shape {W.shape}, got {S.shape}"
        )
    return Tracks(W, S)
