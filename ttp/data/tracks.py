"""2D point tracks for non-rigid structure from motion, as the benchmark sequences store them:
``W`` (2F x P, frame ``f`` is rows ``2f, 2f + 1``; NaN for a missing entry) and optionally the
ground truth ``S`` (3F x P, frame ``f`` is rows ``3f .. 3f + 2``), in a ``.mat`` file (the
sequences of Akhter et al.) or a ``.npz`` archive."""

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

    @property
    def num_frames(self) -> int:
        return self.W.shape[0] // 2

    @property
    def num_points(self) -> int:
        return self.W.shape[1]


def load_tracks(path: str | os.PathLike) -> Tracks:
    """Read ``W`` and, when present, ``S`` from a ``.mat`` or ``.npz`` file.

    Args:
        path: the file.

    Returns:
        :class:`Tracks`.

    Raises:
        FileNotFoundError: no such file.
        ValueError: another suffix, a file that cannot be read (corrupt or truncated), no
            ``W``, or arrays of the wrong layout (``W`` not 2F x P, ``S`` not 3F x P); the
            message names the file.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "tracks.npz"
        >>> np.savez(path, W=np.zeros((4, 5)))
        >>> tracks = load_tracks(path)
        >>> tracks.num_frames, tracks.num_points, tracks.S is None
        (2, 5, True)
    """
    path = Path(path)
    if path.suffix not in (".npz", ".mat"):
        raise ValueError(f"{path}: expected a .mat or .npz file")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    if path.suffix == ".npz" and not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a .npz archive (not a zip file)")
    try:
        if path.suffix == ".npz":
            with np.load(path) as data:
                fields = {k: data[k] for k in data.files}
        else:
            import scipy.io

            fields = scipy.io.loadmat(path)
    except Exception as error:  # numpy, zipfile and scipy raise many kinds on a corrupt file
        raise ValueError(f"{path}: not a readable {path.suffix} file ({error})") from None
    if "W" not in fields:
        raise ValueError(f"{path}: no field W (2F x P tracks)")
    W = np.asarray(fields["W"], dtype=np.float64)
    if W.ndim != 2 or W.shape[0] % 2:
        raise ValueError(f"{path}: expected W of shape (2F, P), got {W.shape}")
    S = np.asarray(fields["S"], dtype=np.float64) if "S" in fields else None
    if S is not None and S.shape != (3 * (W.shape[0] // 2), W.shape[1]):
        raise ValueError(
            f"{path}: expected S of shape (3F, P) = {(3 * (W.shape[0] // 2), W.shape[1])} "
            f"for W of shape {W.shape}, got {S.shape}"
        )
    return Tracks(W, S)
