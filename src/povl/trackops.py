"""Per-track operations on concatenated trajectories, vectorised over all tracks at once.

Rows of all tracks lie in one array, each track a contiguous block; ``first``/``last`` give, for
every row, the index of its track's first and last row. Windows shrink symmetrically near a
track's ends so that no value ever mixes two tracks and the ends are not dragged.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

IntArray = NDArray[np.int64]


def track_bounds(track_codes: np.ndarray) -> tuple[IntArray, IntArray]:
    """``first``, ``last`` row index of each row's track, for rows grouped by track."""
    n = len(track_codes)
    starts = np.flatnonzero(np.concatenate([[True], track_codes[1:] != track_codes[:-1]]))
    ends = np.concatenate([starts[1:], [n]]) - 1
    lengths = ends - starts + 1
    return np.repeat(starts, lengths), np.repeat(ends, lengths)


def moving_average(values: np.ndarray, first: IntArray, last: IntArray, half_window: int) -> np.ndarray:
    """Centred moving average over ``2 * half_window + 1`` rows of the same track."""
    idx = np.arange(len(values))
    half = np.minimum(np.minimum(half_window, idx - first), last - idx)
    csum = np.concatenate([[0.0], np.cumsum(values, dtype=np.float64)])
    return (csum[idx + half + 1] - csum[idx - half]) / (2 * half + 1)


def distance_average(
    values: np.ndarray, travelled: np.ndarray, first: IntArray, last: IntArray, half_width: float
) -> np.ndarray:
    """Average of ``values`` over ``[-half_width, +half_width]`` [m] of distance ``travelled``.

    Weighted by distance, so a vehicle at standstill cannot change the result: lateral motion
    becomes bounded by the distance driven. ``travelled`` must be non-decreasing within a track.
    """
    n = len(values)
    if n == 0:
        return values.copy()
    ds = np.diff(travelled, prepend=travelled[:1])
    ds[first == np.arange(n)] = 0.0
    # area under values(distance), continuous over the whole array
    area = np.cumsum(0.5 * (values + np.roll(values, 1)) * ds)
    # a global, strictly ordered coordinate: tracks are separated by gaps of more than 2 half-widths
    gap = np.where(first == np.arange(n), 4.0 * half_width + 1.0, 0.0)
    coord = np.cumsum(ds + gap)
    start, end = coord[first], coord[last]
    half = np.minimum(np.minimum(half_width, coord - start), end - coord)
    lo, hi = coord - half, coord + half
    mean = (np.interp(hi, coord, area) - np.interp(lo, coord, area)) / np.maximum(hi - lo, 1e-12)
    return np.where(hi - lo > 1e-6, mean, values)


def gradient(values: np.ndarray, first: IntArray, last: IntArray, dt: float) -> np.ndarray:
    """Time derivative per track: central differences inside, one-sided at the ends (0 if one row)."""
    idx = np.arange(len(values))
    lo = np.maximum(idx - 1, first)
    hi = np.minimum(idx + 1, last)
    steps = np.maximum(hi - lo, 1)
    return (values[hi] - values[lo]) / (steps * dt)


def cumulative_max(values: np.ndarray, first: IntArray) -> np.ndarray:
    """Running maximum within each track."""
    offset = np.zeros(len(values))
    is_first = first == np.arange(len(values))
    # shift each track far above every earlier track, take one global running max, shift back
    span = float(np.ptp(values)) + 1.0 if len(values) else 1.0
    offset = np.cumsum(is_first) * span
    return np.maximum.accumulate(values + offset) - offset
