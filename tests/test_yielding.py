"""The lag vehicles of merges and whether they yield, on a real simulated recording and by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from povl.closed_loop.scenarios import RecordingScene
from povl.closed_loop.yielding import lag_events, lag_samples, outcome_probability
from povl.plan.contingency import yields_along
from povl.road import MERGE_SLOT

DT = 0.2


def test_yielding_is_a_speed_drop_of_1_mps_within_3_s() -> None:
    t = np.arange(1, 26) * DT
    keeps = 20.0 * t
    brakes = 20.0 * t - 0.5 * 1.0 * t**2  # 1 m/s² from the entry: 1 m/s slower after 1 s
    late = np.where(t <= 3.2, 20.0 * t, 20.0 * t - 0.5 * 2.0 * (t - 3.2) ** 2)  # only after 3 s
    assert yields_along(np.stack([keeps, brakes, late]), np.full(3, 20.0), DT).tolist() == [False, True, False]
    # speeding up is not yielding, nor is a drop of 0.9 m/s
    assert not yields_along(22.0 * t, np.array(20.0), DT)
    assert not yields_along(np.minimum(20.0 * t, 20.0 * t - 0.9 * (t - 1.0)).clip(min=0), np.array(20.0), DT)


def test_the_probability_of_the_truth_sums_the_modes_that_did_what_it_did() -> None:
    t = np.arange(1, 26) * DT
    modes = np.stack([20.0 * t, 20.0 * t - 0.5 * 2.0 * t**2])[None].repeat(2, axis=0)  # (2 events, 2 modes, H)
    weight = np.array([[0.7, 0.3], [0.7, 0.3]])
    p = outcome_probability(modes, weight, np.full(2, 20.0), np.array([True, False]), DT)
    np.testing.assert_allclose(p, [0.3, 0.7])


def test_every_lag_vehicle_is_lane_1s_nearest_behind_the_merging_vehicle_at_its_entry(
        test_scene: RecordingScene) -> None:
    scene = test_scene
    events = lag_events(scene)
    assert len(events.rows) > 5, "the short recording has merges with lag vehicles"
    road = scene.road
    for row, merging, step in zip(events.rows, events.merging_track, events.entry_step, strict=True):
        at = scene.rows_at(int(step))
        merger = at[scene.track_id[at] == merging][0]
        assert road.slot_of(scene.s[merger:merger + 1], scene.d[merger:merger + 1])[0] == MERGE_SLOT
        edge = road.boundary_d(MERGE_SLOT + 1, scene.s[merger:merger + 1])[0]
        assert scene.d[merger] + 0.5 * scene.width[merger] > edge
        lane1 = at[road.slot_of(scene.s[at], scene.d[at]) == MERGE_SLOT + 1]
        behind = lane1[scene.s[lane1] < scene.s[merger]]
        assert row == behind[np.argmax(scene.s[behind])]
        assert scene.step[row] == step
        # the merging vehicle's centre does enter lane 1 later
        later = np.flatnonzero((scene.track_id == merging) & (scene.step > step))
        assert (road.slot_of(scene.s[later], scene.d[later]) == MERGE_SLOT + 1).any()
    assert (events.gap > -5.0).all(), "the lag vehicle is behind the merging one"


def test_the_lag_samples_outcome_is_the_recorded_speed_drop(short_prepared: Path, test_scene: RecordingScene) -> None:
    """The verdict from the samples' recorded futures agrees with the scene's own speeds of the lag
    vehicle over the 3 s (central differences of its track), wherever the drop is clear of the
    threshold by 0.3 m/s: the future is the lag vehicle's, along its path, from the entry."""
    lags = lag_samples(short_prepared)
    assert len(lags.yielded) > 5 and lags.batch.future.shape[1:] == (25, 2)
    assert (lags.batch.observation_length >= 2).all()
    here = (lags.recording_id == test_scene.recording_id) & (lags.road_key == test_scene.road_key)
    rows = lags.scene_row[here]
    ahead = rows[:, None] + np.arange(1, 16)[None, :]
    assert (test_scene.track_id[ahead] == test_scene.track_id[rows][:, None]).all()
    drop = test_scene.vs[rows] - test_scene.vs[ahead].min(axis=1)
    clear = np.abs(drop - 1.0) > 0.3
    assert clear.sum() > 0.5 * len(drop) > 2
    np.testing.assert_array_equal(lags.yielded[here][clear], drop[clear] >= 1.0)
    assert lags.yielded.any() and not lags.yielded.all(), "both outcomes occur"
