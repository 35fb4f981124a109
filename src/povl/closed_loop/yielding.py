"""The lag vehicles of merges: whether they yield, and the probability a forecast gives what they did.

A **merge** is a vehicle whose centre moves from the acceleration lane (slot ``MERGE_SLOT``) into
main lane 1. Its **entry** is the first step at which its body reaches into lane 1 (its left edge,
``d + width / 2``, beyond lane 1's right boundary) while its centre is still on the acceleration
lane. Its **lag vehicle** is the nearest vehicle with its centre in lane 1 behind it at the entry.

The lag vehicle **yields** when, within 3 s (15 steps at 5 Hz) after the entry, its speed along
its path falls at least 1 m/s below its speed-keeping prediction (its speed at the entry, kept);
otherwise it **does not yield** (:func:`~povl.plan.contingency.yields_along`, the rule the
contingency planner splits a forecast's modes by). Speeds are the mean speeds of the steps, from
consecutive positions, for the recorded future and for every forecast alike.

A forecast made at the entry gives each outcome a probability: a K-mode model the summed
probability of its modes whose mean trajectory yields, a unimodal one the share of trajectories
drawn from its Gaussian (:func:`~povl.models.mixture.sample_unimodal`) that yield. The score is the
probability it gives the outcome that happened, per outcome.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.scenarios import RecordingScene
from povl.errors import PovlInputError
from povl.features.samples import Batch
from povl.plan.contingency import yields_along
from povl.road import MERGE_SLOT


@dataclass(frozen=True)
class LagEvents:
    """The lag vehicles of one carriageway's merges (``E`` of them).

    Attributes:
        rows: ``(E,)`` each lag vehicle's row in the scene at the entry.
        merging_track, lag_track: ``(E,)`` the track ids of the merging and the lag vehicle.
        entry_step: ``(E,)`` the entry's 5-Hz step.
        speed: ``(E,)`` the lag vehicle's speed along the road at the entry [m/s].
        gap: ``(E,)`` bumper gap from the lag vehicle's front to the merging vehicle's rear [m].
    """

    rows: NDArray[np.int64]
    merging_track: NDArray[np.int64]
    lag_track: NDArray[np.int64]
    entry_step: NDArray[np.int64]
    speed: NDArray[np.float64]
    gap: NDArray[np.float64]


def lag_events(scene: RecordingScene) -> LagEvents:
    """Every merge of ``scene`` that has a lag vehicle at its entry (module docstring)."""
    road = scene.road
    slot = road.slot_of(scene.s, scene.d)
    inner_edge = road.boundary_d(MERGE_SLOT + 1, scene.s)
    reaching = (slot == MERGE_SLOT) & (scene.d + 0.5 * scene.width > inner_edge)
    merges = _tracks_that_reach(scene.track_id, slot, MERGE_SLOT + 1)
    candidates = np.flatnonzero(reaching & np.isin(scene.track_id, merges))
    # the first reaching row of each merging track (rows of a track are in step order)
    _, first = np.unique(scene.track_id[candidates], return_index=True)
    entries = candidates[first]
    rows, merging, lag, steps, gaps = [], [], [], [], []
    for entry in entries:  # one per merge (hundreds per recording), each a lookup of one step's rows
        at = scene.rows_at(int(scene.step[entry]))
        behind = at[(slot[at] == MERGE_SLOT + 1) & (scene.s[at] < scene.s[entry])]
        if len(behind) == 0:
            continue
        nearest = int(behind[np.argmax(scene.s[behind])])
        rows.append(nearest)
        merging.append(int(scene.track_id[entry]))
        lag.append(int(scene.track_id[nearest]))
        steps.append(int(scene.step[entry]))
        gaps.append(float(scene.s[entry] - scene.s[nearest] - 0.5 * (scene.length[entry] + scene.length[nearest])))
    index = np.array(rows, np.int64)
    return LagEvents(index, np.array(merging, np.int64), np.array(lag, np.int64), np.array(steps, np.int64),
                     scene.vs[index].astype(np.float64), np.array(gaps, np.float64))


def _tracks_that_reach(track_id: NDArray[np.int64], slot: NDArray[np.int64], target: int) -> NDArray[np.int64]:
    """The tracks with a row whose centre is in ``target`` after one in the slot below it."""
    same = np.r_[False, track_id[1:] == track_id[:-1]]
    was_below = np.r_[False, slot[:-1] == target - 1]
    return np.unique(track_id[same & was_below & (slot == target)])


def outcome_probability(ds: NDArray[np.float64], weight: NDArray[np.float64], speed: NDArray[np.float64],
                        yielded: NDArray[np.bool_], dt: float) -> NDArray[np.float64]:
    """``(E,)`` the probability forecasts give the outcome that happened: ``ds`` ``(E, M, H)`` [m] are
    ``M`` trajectories per event (modes' means or samples) with weights ``weight`` ``(E, M)`` summing
    to 1; ``speed`` ``(E,)`` the kept speeds [m/s]; ``yielded`` ``(E,)`` what the lag vehicle did."""
    their = yields_along(ds, speed[:, None], dt)
    return (weight * (their == yielded[:, None])).sum(axis=1)


@dataclass(frozen=True)
class LagSamples:
    """The lag vehicles of a prepared folder's split as model inputs (``E`` of them).

    Attributes:
        batch: their observations at the entry and recorded futures (:class:`~povl.features.samples.Batch`).
        speed: ``(E,)`` their speeds at the entry [m/s]; yielded: ``(E,)`` whether each yielded.
        cluster: ``(E,)`` the merging vehicle's key (recording * TRACK_CODE + track): the bootstrap's unit.
        gap: ``(E,)`` the bumper gap to the merging vehicle at the entry [m].
        recording_id, road_key, scene_row: ``(E,)`` where each lag vehicle is: its row in the
            :class:`~povl.closed_loop.scenarios.RecordingScene` of that recording and carriageway.
    """

    batch: Batch
    speed: NDArray[np.float64]
    yielded: NDArray[np.bool_]
    cluster: NDArray[np.int64]
    gap: NDArray[np.float64]
    recording_id: NDArray[np.int64]
    road_key: NDArray[np.int64]
    scene_row: NDArray[np.int64]


def lag_samples(prepared_dir: Path, split: str = "test") -> LagSamples:
    """The lag vehicles of every merge of the ``split`` recordings of a prepared folder whose entry row is
    a prepared sample (a full future recorded), observed for up to ``max_observation`` steps."""
    from povl.closed_loop.scenarios import load_scene, road_keys
    from povl.eval.evaluate import TRACK_CODE
    from povl.features import FeatureConfig, open_prepared
    from povl.features.samples import make_batch

    manifest, recordings = open_prepared(prepared_dir)
    config = FeatureConfig.from_json(manifest["config"])
    records = {r["recording_id"]: r for r in manifest["recordings"]}
    dt = 1.0 / config.sample_rate_hz
    batches, speeds, clusters, gaps, where = [], [], [], [], []
    for prepared in (r for r in recordings if r.split == split):
        direction = np.asarray(prepared.arrays["direction"])
        samples = np.asarray(prepared.arrays["sample_row"])
        for key in road_keys(prepared):
            scene = load_scene(prepared, records[prepared.recording_id], dt, key)
            events = lag_events(scene)
            offset = int(np.flatnonzero(direction == key)[0]) if (direction == key).any() else 0
            rows = events.rows + offset  # the scene's rows are its carriageway's slice of the folder's
            keep = np.isin(rows, samples)
            if not keep.any():
                continue
            lengths = np.minimum(scene.segment_position[events.rows[keep]] + 1, config.max_observation)
            batches.append(make_batch(prepared.arrays["features"], prepared.arrays["frenet"], prepared.arrays["path"],
                                      rows[keep], lengths.astype(np.int64), config))
            speeds.append(events.speed[keep])
            clusters.append(prepared.recording_id * TRACK_CODE + events.merging_track[keep])
            gaps.append(events.gap[keep])
            where.append(np.stack([np.full(int(keep.sum()), prepared.recording_id), np.full(int(keep.sum()), key),
                                   events.rows[keep]], axis=1))
    if not batches:
        raise PovlInputError(f"{prepared_dir}: no merge of the {split} recordings has a lag vehicle")
    batch = Batch.concatenate(batches)
    speed = np.concatenate(speeds)
    located = np.concatenate(where).astype(np.int64)
    return LagSamples(batch, speed, yields_along(batch.future[..., 0].astype(np.float64), speed, dt),
                      np.concatenate(clusters), np.concatenate(gaps), located[:, 0], located[:, 1], located[:, 2])
