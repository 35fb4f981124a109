"""Samples: every (track, current step, observation length) combination, indexed, never materialised.

Per-row arrays of a recording stay on disk (memory-mapped); a sample is a row index (its current
step) and an observation length. A batch slices the observation window and the future from the
per-row arrays on the fly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from povl.features.config import FeatureConfig
from povl.road import PATH_MAIN


def sample_index(segment: NDArray[np.int64], config: FeatureConfig) -> tuple[NDArray[np.int64], NDArray[np.int8]]:
    """All samples of rows grouped by contiguous segment: ``(current_row, observation_length)``.

    A row is a current step when its segment has at least ``min_observation - 1`` steps before it
    and ``horizon`` steps after it; it yields one sample for each length from ``min_observation``
    to ``min(max_observation, steps observed so far)``.
    """
    n = len(segment)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int8)
    starts = np.flatnonzero(np.concatenate([[True], segment[1:] != segment[:-1]]))
    ends = np.concatenate([starts[1:], [n]])
    lengths = ends - starts
    position = np.arange(n) - np.repeat(starts, lengths)
    remaining = np.repeat(ends, lengths) - 1 - np.arange(n)
    valid = (position >= config.min_observation - 1) & (remaining >= config.horizon)
    rows = np.flatnonzero(valid)
    counts = np.minimum(config.max_observation, position[rows] + 1) - config.min_observation + 1
    sample_row = np.repeat(rows, counts)
    first_of_row = np.repeat(np.cumsum(counts) - counts, counts)
    sample_len = config.min_observation + (np.arange(len(sample_row)) - first_of_row)
    return sample_row.astype(np.int64), sample_len.astype(np.int8)


@dataclass
class Batch:
    """The single contract between data and model.

    Attributes:
        observation: ``(B, T_max, 38)`` float32 features, zero in padded steps; the most recent
            step is always the last slot.
        padding_mask: ``(B, T_max)`` bool, True where a step is padding.
        observation_length: ``(B,)`` int, observed steps (2..T_max).
        future: ``(B, H, 2)`` float32 displacements ``(ds, dd)`` [m] of the next ``H`` steps from
            the current position, in the frame of the target's path at the current step.
        origin: ``(B, 2)`` float64 current ``(s, d)`` [m] in that frame.
        path: ``(B,)`` int8 that frame (0 main carriageway, ``r + 1`` ramp ``r``'s path).
    """

    observation: NDArray[np.float32]
    padding_mask: NDArray[np.bool_]
    observation_length: NDArray[np.int64]
    future: NDArray[np.float32]
    origin: NDArray[np.float64]
    path: NDArray[np.int8]

    @classmethod
    def concatenate(cls, batches: Sequence[Batch]) -> Batch:
        """One batch of the samples of ``batches``, in their order."""
        return cls(*(np.concatenate([getattr(b, f.name) for b in batches]) for f in fields(cls)))


def observation_window(
    features: NDArray[np.float32], rows: NDArray[np.int64], lengths: NDArray[np.int64], t_max: int
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """The last ``lengths`` rows up to each of ``rows``, front-padded to ``t_max`` steps.

    Returns ``(observation (B, t_max, F), padding_mask (B, t_max))``; padded steps are zero.
    """
    offsets = np.arange(-t_max + 1, 1)
    window = rows[:, None] + offsets[None, :]
    padded = offsets[None, :] <= -np.asarray(lengths)[:, None]
    window = np.where(padded, rows[:, None], window)
    observation = np.asarray(features[window.ravel()]).reshape(len(rows), t_max, -1).copy()
    observation[padded] = 0.0
    return observation, padded


def observation_batch(
    features: NDArray[np.float32],
    frenet: NDArray[np.float64],
    path: NDArray[np.int8],
    rows: NDArray[np.int64],
    lengths: NDArray[np.int64],
    config: FeatureConfig,
) -> Batch:
    """A batch of observations only, as a predictor sees them online: ``future`` is zero.

    Args: as :func:`make_batch`; ``rows`` need no recorded future.
    """
    observation, padded = observation_window(features, rows, lengths, config.max_observation)
    current_path = np.asarray(path[rows])
    column = np.where(current_path != PATH_MAIN, 2, 0)
    now = np.asarray(frenet[rows])
    index = np.arange(len(rows))
    origin = np.stack([now[index, column], now[index, column + 1]], axis=1)
    future = np.zeros((len(rows), config.horizon, 2), np.float32)
    return Batch(observation, padded, np.asarray(lengths, np.int64), future, origin, current_path)


def make_batch(
    features: NDArray[np.float32],
    frenet: NDArray[np.float64],
    path: NDArray[np.int8],
    rows: NDArray[np.int64],
    lengths: NDArray[np.int64],
    config: FeatureConfig,
) -> Batch:
    """Slice a batch of samples ``(rows, lengths)`` out of one recording's per-row arrays.

    Args:
        features: ``(N, 38)`` per-row features.
        frenet: ``(N, 4)`` per-row ``s_main, d_main, s_ramp, d_ramp`` [m] (ramp: see ``Scene.s_slip``).
        path: ``(N,)`` per-row associated path.
    """
    batch = observation_batch(features, frenet, path, rows, lengths, config)
    horizon = config.horizon
    column = np.where(batch.path != PATH_MAIN, 2, 0)
    future_rows = rows[:, None] + np.arange(1, horizon + 1)[None, :]
    fut = np.asarray(frenet[future_rows.ravel()]).reshape(len(rows), horizon, 4)
    s_f = np.take_along_axis(fut, column[:, None, None].repeat(horizon, 1), axis=2)[..., 0]
    d_f = np.take_along_axis(fut, (column + 1)[:, None, None].repeat(horizon, 1), axis=2)[..., 0]
    batch.future = np.stack([s_f - batch.origin[:, :1], d_f - batch.origin[:, 1:]], axis=2).astype(np.float32)
    return batch
