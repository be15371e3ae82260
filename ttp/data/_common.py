"""Helpers the data modules share: index checking and the integer hash behind their seeds and
splits."""

from __future__ import annotations

import operator

__all__ = ["as_index", "splitmix64"]


def splitmix64(x: int) -> int:
    """SplitMix64's output function of a 64-bit integer: a fast hash whose outputs are well
    spread even for consecutive inputs (Steele, Lea & Flood, OOPSLA 2014)."""
    x = (x + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return x ^ (x >> 31)


def as_index(index: object) -> int:
    """An integer index (Python, numpy or a one-element integer tensor), or a TypeError."""
    if isinstance(index, bool):
        raise TypeError(f"index: expected an int, got {index!r}")
    try:
        return operator.index(index)
    except TypeError:
        raise TypeError(f"index: expected an int, got {index!r}") from None
