"""The reactive world: SUMO co-simulated through libsumo, with the EV moved in it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from povl.closed_loop.forecasters import GroundTruthForecaster, ModelForecaster
from povl.closed_loop.scenario_runner import WORLD_POINTS, ClosedLoop, ClosedLoopParams
from povl.closed_loop.scenarios import RecordingScene, find_merge_scenarios, load_scene
from povl.closed_loop.sumo_world import SumoWorld, recording_spec
from povl.closed_loop.world import ReplayWorld, Snapshot
from povl.errors import PovlInputError
from povl.features import FeatureConfig, open_prepared
from povl.models import KinematicPredictor
from povl.road import MERGE_SLOT


@pytest.fixture(scope="module")
def test_record(short_prepared: Path) -> dict:
    manifest, _ = open_prepared(short_prepared)
    return next(r for r in manifest["recordings"] if r["split"] == "test")


@pytest.fixture(scope="module")
def scene(short_prepared: Path, test_record: dict) -> RecordingScene:
    _, recordings = open_prepared(short_prepared)
    prepared = next(r for r in recordings if r.recording_id == test_record["recording_id"])
    return load_scene(prepared, test_record, 0.2)


@pytest.fixture(scope="module")
def world(scene: RecordingScene, test_record: dict):
    mpc = ClosedLoopParams().mpc
    w = SumoWorld(scene, recording_spec(test_record), (mpc.vehicle.length, mpc.vehicle.width))
    yield w
    w.close()


def _cv(config: FeatureConfig) -> ModelForecaster:
    cv = KinematicPredictor("cv", config.horizon, 1.0 / config.sample_rate_hz)
    return ModelForecaster(cv, config, fallback=cv)


def test_the_resimulation_reproduces_the_recording_at_a_scenario_start(scene: RecordingScene, world: SumoWorld) -> None:
    scenario = find_merge_scenarios(scene)[0]
    world.reset(scenario, 0)
    recorded = ReplayWorld(scene)
    recorded.reset(scenario, 0)
    sumo, replay = world.others(), recorded.others()
    assert len(sumo) >= 5 and set(replay.track_id) <= set(sumo.track_id)
    order = np.argsort(sumo.track_id)
    same = order[np.searchsorted(sumo.track_id[order], replay.track_id)]
    assert np.abs(sumo.s[same] - replay.s).max() < 0.2
    assert np.abs(sumo.d[same] - replay.d).max() < 0.2
    np.testing.assert_allclose(sumo.length[same], replay.length)
    np.testing.assert_allclose(world.ev_start()[[0, 2]], recorded.ev_start()[[0, 2]], atol=0.2)


def test_recorded_positions_are_centres_half_a_length_behind_sumos_front_bumper(
        scene: RecordingScene, world: SumoWorld) -> None:
    import libsumo

    scenario = find_merge_scenarios(scene)[0]
    world.reset(scenario, 0)
    recorded = ReplayWorld(scene)
    recorded.reset(scenario, 0)
    replay = recorded.others()
    k = replay.kinematics
    half = 0.5 * replay.length
    fronts = np.stack([k[:, 0] + half * np.cos(k[:, 2]), k[:, 1] + half * np.sin(k[:, 2])], axis=1)
    sumo_xy = np.array([libsumo.vehicle.getPosition(v) for v in libsumo.vehicle.getIDList()])
    nearest = np.argmin(np.hypot(*(fronts[:, None, :] - sumo_xy[None, :, :]).transpose(2, 0, 1)), axis=1)
    to_front = np.hypot(*(fronts - sumo_xy[nearest]).T)
    to_centre = np.hypot(*(k[:, :2] - sumo_xy[nearest]).T)
    assert len(replay) >= 5
    assert np.median(to_front) < 0.1 and np.quantile(to_front, 0.9) < 0.3
    np.testing.assert_allclose(to_centre, half, atol=0.3)  # trucks (16.5 m) and cars alike


def test_the_ev_in_sumo_is_where_the_planner_put_it_at_every_step_and_reruns_are_identical(
        scene: RecordingScene, world: SumoWorld) -> None:
    config = FeatureConfig()
    loop = ClosedLoop(ClosedLoopParams(), config)
    scenario = find_merge_scenarios(scene)[0]
    errors: list[float] = []
    advance = world.advance

    def checked(states, signal=0):
        advance(states, signal)
        if states is not None:
            errors.append(float(np.hypot(*(world.ev_position() - states[-1][[0, 2]]))))

    world.advance = checked  # type: ignore[method-assign]
    try:
        first = loop.run(scene, scenario, _cv(config), world=world)
    finally:
        world.advance = advance  # type: ignore[method-assign]
    assert first.world == "sumo" and len(errors) == len(first.controls) >= 10
    assert max(errors) < 0.1
    again = loop.run(scene, scenario, _cv(config), world=world)
    np.testing.assert_array_equal(first.states, again.states)
    np.testing.assert_array_equal(first.clearance, again.clearance)
    with pytest.raises(PovlInputError, match="replay world"):
        loop.run(scene, scenario, GroundTruthForecaster(config.horizon), world=world)


def test_a_follower_brakes_for_an_ev_that_cuts_in_front_of_it(scene: RecordingScene, world: SumoWorld) -> None:
    road = scene.road
    picked = None
    for scenario in find_merge_scenarios(scene):
        world.reset(scenario, 0)
        start = world.ev_start()
        others = world.others()
        lane1 = np.flatnonzero((road.slot_of(others.s, others.d) == MERGE_SLOT + 1) & (others.vs > 8.0)
                               & (others.s < start[0] + 40.0) & (others.s > start[0] - 60.0))
        if len(lane1):
            picked = (scenario, others.take(lane1[[np.argmax(others.s[lane1])]]))
            break
    assert picked is not None, "a main-lane vehicle near a merging vehicle"
    scenario, follower = picked
    world.reset(scenario, 0)
    track, s0, v0 = int(follower.track_id[0]), float(follower.s[0]), float(follower.vs[0])
    lane_d = float(0.5 * (road.boundary_d(MERGE_SLOT + 1, np.array([s0 + 14.0]))
                          + road.boundary_d(MERGE_SLOT + 2, np.array([s0 + 14.0])))[0])
    ev_speed, dt = 0.5 * v0, scene.dt
    steps = 20
    ev_s = s0 + 14.0 + ev_speed * dt * np.arange(1, steps + 1)
    speeds, follower_s = [], []
    for k in range(steps):  # the EV appears 14 m ahead of the follower in its lane at half its speed
        sub = np.linspace(ev_s[k] - ev_speed * dt, ev_s[k], WORLD_POINTS + 1)[1:]
        states = np.zeros((WORLD_POINTS, 6))
        states[:, 0], states[:, 1], states[:, 2] = sub, ev_speed, lane_d
        world.advance(states)
        now = world.others()
        mine = np.flatnonzero(now.track_id == track)
        assert len(mine) == 1
        speeds.append(world.speed_of(track))
        follower_s.append(float(now.s[mine[0]]))
    # the recorded follower drives on and would have run into the EV within these 4 s
    step = np.asarray(scene.arrays["step"])
    rows = np.flatnonzero((np.asarray(scene.arrays["track_id"]) == track) & (step > scenario.start_step)
                          & (step <= scenario.start_step + steps))
    n = len(rows)
    assert n >= 10
    recorded_gap = ev_s[:n] - scene.s[rows] - 0.5 * (scene.length[rows] + world.ev_size[0])
    assert recorded_gap.min() < 0.0
    # SUMO's driver brakes hard and keeps behind the EV
    assert min(speeds) < v0 - 4.0
    gap = ev_s - np.array(follower_s) - 0.5 * (float(follower.length[0]) + world.ev_size[0])
    assert gap.min() > -0.5


def test_the_sumo_world_needs_the_generators_manifest(test_record: dict, tmp_path: Path) -> None:
    copy = dict(test_record)
    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(test_record["tracks_file"], data / Path(test_record["tracks_file"]).name)
    copy["tracks_file"] = str(data / Path(test_record["tracks_file"]).name)
    with pytest.raises(PovlInputError, match="can only be replayed"):
        recording_spec(copy)
    manifest = json.loads((Path(test_record["tracks_file"]).parent.parent / "benchmark.json").read_text())
    manifest["config"]["generator_version"] = -1
    (tmp_path / "benchmark.json").write_text(json.dumps(manifest))
    with pytest.raises(PovlInputError, match="regenerate"):
        recording_spec(copy)


def test_snapshot_of_rows_is_the_scene(scene: RecordingScene) -> None:
    rows = scene.rows_at(scene.first_step + 10)
    snap = Snapshot.of_rows(scene, rows)
    np.testing.assert_array_equal(snap.s, scene.s[rows])
    np.testing.assert_array_equal(snap.take(np.array([1, 0])).track_id, snap.track_id[[1, 0]])


def test_forked_runs_from_the_shared_warm_up_equal_fresh_runs(scene: RecordingScene, world: SumoWorld) -> None:
    """Each forecaster's run forked from the state at the warm-up start is the run a fresh re-simulation
    gives, to the bit, new vehicles' track ids included; the parent's simulation stays the recording's."""
    from povl.closed_loop.forked_runs import run_forecasters

    config = FeatureConfig()
    loop = ClosedLoop(ClosedLoopParams(), config)
    first, second = find_merge_scenarios(scene)[:2]
    forecasters = [_cv(config), _cv(config)]
    counter = world.carried()
    fresh = []
    for scenario in (first, second):
        for forecaster in forecasters:
            world._clean = False  # as after any EV run: the next reset re-simulates from time 0
            fresh.append(loop.run(scene, scenario, forecaster, record=True, world=world))
    world._clean = False
    after_fresh = world.carried()
    world.carry(counter)
    forked = [*run_forecasters(loop, scene, first, forecasters, world, record=True),
              *run_forecasters(loop, scene, second, forecasters, world, record=True)]
    assert world._clean, "the parent never moved the EV"
    assert world.carried() == after_fresh, "the new-id counter goes on as in one process"
    assert len(forked) == len(fresh) == 4
    for a, b in zip(fresh, forked, strict=True):
        assert a.world == b.world == "sumo"
        for name in ("states", "controls", "clearance", "ittc", "ttc", "plan_distance", "collision", "at_fault"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert (a.merged, a.merge_step, a.commit_step) == (b.merged, b.merge_step, b.commit_step)
        for seen_a, seen_b in zip(a.perceived, b.perceived, strict=True):
            np.testing.assert_array_equal(seen_a.track_id, seen_b.track_id)
            np.testing.assert_array_equal(seen_a.kinematics, seen_b.kinematics)
