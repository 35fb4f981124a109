"""Selecting the 10 surrounding vehicles of every target vehicle at every step, vectorised.

All rows of a scene are sorted by (step, lane slot, s); the neighbours of a target in a lane are
then found by binary search in that lane's block of the same step.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from povl.features.config import SURROUNDING_SLOTS


def surrounding_rows(
    step: NDArray[np.int64], slot: NDArray[np.int64], s: NDArray[np.float64], n_slots: int
) -> NDArray[np.int64]:
    """Row index of each surrounding vehicle, ``(N, 10)``, -1 where there is none.

    Args:
        step: ``(N,)`` sample step of each row.
        slot: ``(N,)`` lane slot of each row (0..n_slots-1).
        s: ``(N,)`` main-frame longitudinal position [m].
        n_slots: number of lane slots.

    Slots follow :data:`SURROUNDING_SLOTS`: preceding and following in the own lane, then the
    closest and the second-closest preceding and following vehicle in the right lane and in the
    left lane. A vehicle exactly level with the target counts as following.
    """
    n = len(step)
    out = np.full((n, len(SURROUNDING_SLOTS)), -1, dtype=np.int64)
    if n == 0:
        return out
    lanes = n_slots + 2  # room for the offsets -1 and +1 beyond the outer slots
    s_lo = float(s.min())
    span = float(s.max()) - s_lo + 1.0
    group = (step - step.min()) * lanes + (slot + 1)
    key = group * span + (s - s_lo)
    order = np.argsort(key, kind="stable")
    key_sorted = key[order]
    group_sorted = group[order]
    for column, (lane_offset, ahead, rank) in enumerate(SURROUNDING_SLOTS):
        target_group = group + lane_offset
        query = target_group * span + (s - s_lo)
        if ahead:
            pos = np.searchsorted(key_sorted, query, side="right") + rank
        else:
            pos = np.searchsorted(key_sorted, query, side="left") - 1 - rank
        valid = (pos >= 0) & (pos < n)
        pos_c = np.clip(pos, 0, n - 1)
        valid &= group_sorted[pos_c] == target_group
        out[:, column] = np.where(valid, order[pos_c], -1)
    return out
