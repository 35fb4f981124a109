"""Samples of one split over all its prepared recordings, as one index space."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from povl.features.cache import PreparedRecording
from povl.features.config import FeatureConfig
from povl.features.samples import Batch, make_batch


class SplitSamples:
    """All samples of the recordings of one split; global index = offset of recording + local index."""

    def __init__(self, recordings: list[PreparedRecording], config: FeatureConfig, fixed_length: bool = False):
        self.recordings = recordings
        self.config = config
        counts = [len(r.arrays["sample_row"]) for r in recordings]
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        if fixed_length:  # only full 15-step observations (the fixed-length baseline)
            eligible = [
                np.flatnonzero(np.asarray(r.arrays["sample_len"]) == config.max_observation) + off
                for r, off in zip(recordings, self.offsets[:-1], strict=True)
            ]
            self.eligible: NDArray[np.int64] | None = np.concatenate(eligible) if eligible else np.zeros(0, np.int64)
        else:
            self.eligible = None

    def __len__(self) -> int:
        return int(self.offsets[-1]) if self.eligible is None else len(self.eligible)

    def draw(self, rng: np.random.Generator, size: int) -> NDArray[np.int64]:
        """``size`` global sample indices drawn uniformly (with replacement), sorted for locality."""
        picks = rng.integers(0, len(self), size)
        chosen = picks if self.eligible is None else self.eligible[picks]
        return np.sort(chosen)

    def current_rows(self, indices: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Each sample's recording position in the list and its current row in that recording."""
        which = np.searchsorted(self.offsets, indices, side="right") - 1
        rows = np.empty(len(indices), np.int64)
        for position in np.unique(which):
            local = indices[which == position] - self.offsets[position]
            rows[which == position] = np.asarray(self.recordings[position].arrays["sample_row"][local])
        return which, rows

    def batch(self, indices: NDArray[np.int64]) -> tuple[Batch, NDArray[np.int64]]:
        """The batch of global ``indices`` (sorted) and each sample's recording position in the list."""
        which = np.searchsorted(self.offsets, indices, side="right") - 1
        parts, owners = [], []
        for position in np.unique(which):
            rec = self.recordings[position]
            local = indices[which == position] - self.offsets[position]
            rows = np.asarray(rec.arrays["sample_row"][local])
            lengths = np.asarray(rec.arrays["sample_len"][local]).astype(np.int64)
            parts.append(make_batch(rec.arrays["features"], rec.arrays["frenet"], rec.arrays["path"], rows,
                                    lengths, self.config))
            owners.append(np.full(len(local), position))
        if not parts:
            raise ValueError("empty batch")
        cat = {name: np.concatenate([getattr(p, name) for p in parts]) for name in vars(parts[0])}
        return Batch(**cat), np.concatenate(owners)
