"""The IDM world: recorded vehicles on their recorded paths, braking for the EV, on a real recording."""

from __future__ import annotations

import numpy as np
import pytest

from povl.closed_loop.decisions import gap_decisions
from povl.closed_loop.forecasters import ModelForecaster
from povl.closed_loop.idm_world import IdmWorld, TrackTable
from povl.closed_loop.scenario_runner import ClosedLoop
from povl.closed_loop.scenarios import RecordingScene, Scenario, find_scenarios
from povl.closed_loop.scoring import trace_of
from povl.closed_loop.world import ReplayWorld, Snapshot
from povl.features import FeatureConfig
from povl.models import KinematicPredictor

POINTS = 5
EV_SIZE = (4.7, 1.9)


@pytest.fixture(scope="module")
def scene(test_scene: RecordingScene) -> RecordingScene:
    return test_scene


@pytest.fixture(scope="module")
def scenario(scene: RecordingScene) -> Scenario:
    return find_scenarios(scene, (0,))[0]


def recorded_ev_path(scene: RecordingScene, scenario: Scenario, k: int) -> np.ndarray:
    """``(POINTS, 6)`` planning states of the replaced vehicle over step ``k`` after the start, as its
    recording has it (heading 0, speed along the road)."""
    rows = np.flatnonzero(scene.track_id == scenario.track_id)
    rows = rows[np.argsort(scene.step[rows])]
    at = {int(scene.step[r]): r for r in rows}
    a, b = at[scenario.start_step + k], at[scenario.start_step + k + 1]
    w = (np.arange(1, POINTS + 1) / POINTS)[:, None]
    one = np.array([[scene.s[a], scene.vs[a], scene.d[a], scene.vd[a], 0.0, 0.0]])
    two = np.array([[scene.s[b], scene.vs[b], scene.d[b], scene.vd[b], 0.0, 0.0]])
    return (1.0 - w) * one + w * two


def by_track(snapshot: Snapshot) -> dict[int, tuple[float, float]]:
    return {int(i): (float(s), float(d)) for i, s, d in zip(snapshot.track_id, snapshot.s, snapshot.d, strict=True)}


def test_an_ev_that_keeps_to_the_replaced_vehicle_s_recording_leaves_the_world_a_replay(
        scene: RecordingScene, scenario: Scenario) -> None:
    idm, replay = IdmWorld(scene, EV_SIZE), ReplayWorld(scene)
    for world in (idm, replay):
        world.reset(scenario, 3)
        for _ in range(3):
            world.advance(None)
    steps = min(20, int((scene.track_id == scenario.track_id).sum()) - 5)
    assert steps >= 10
    for k in range(steps):
        path = recorded_ev_path(scene, scenario, k)
        idm.advance(path)
        replay.advance(path)
        mine, theirs = by_track(idm.others()), by_track(replay.others())
        assert mine.keys() == theirs.keys()
        for track, (s, d) in theirs.items():
            assert mine[track] == pytest.approx((s, d), abs=1e-6), (k, track)
    assert idm.attached[idm.active].all()


def test_no_vehicle_runs_into_an_ev_standing_in_its_lane(scene: RecordingScene, scenario: Scenario) -> None:
    idm, replay = IdmWorld(scene, EV_SIZE), ReplayWorld(scene)
    idm.reset(scenario, 0)
    replay.reset(scenario, 0)
    now = replay.others()
    moving = np.flatnonzero((now.vs > 15.0) & (np.abs(now.d) < 6.0))
    assert len(moving), "a vehicle drives on the main carriageway at the start"
    follower = moving[np.argmin(now.s[moving])]  # the rear-most: it reaches the EV within the recording
    ev = np.array([now.s[follower] + 40.0, 0.0, now.d[follower], 0.0, 0.0, 0.0])
    path = np.repeat(ev[None], POINTS, axis=0)
    hits = {"idm": 0, "replay": 0}
    for _ in range(40):
        for name, world in (("idm", idm), ("replay", replay)):
            world.advance(path)
            them = world.others()
            level = np.abs(them.s - ev[0]) < 0.5 * (them.length + EV_SIZE[0])
            beside = np.abs(them.d - ev[2]) < 0.5 * (them.width + EV_SIZE[1])
            hits[name] += int((level & beside).sum())
    assert hits["replay"] > 0, "the replayed traffic drives through the standing EV"
    assert hits["idm"] == 0, "the IDM world's stops behind it"
    stopped = idm.others()
    mine = np.abs(stopped.d - ev[2]) < 0.5 * (stopped.width + EV_SIZE[1])
    queue = np.flatnonzero(mine & (stopped.s < ev[0]))
    assert len(queue), "a queue forms behind it"
    assert stopped.vs[queue[np.argmax(stopped.s[queue])]] < 0.5, "its first vehicle stands"


def test_a_closed_loop_in_the_idm_world_is_judged_on_the_futures_it_realised(
        scene: RecordingScene, scenario: Scenario) -> None:
    loop = ClosedLoop()
    world = IdmWorld(scene, (loop.params.mpc.vehicle.length, loop.params.mpc.vehicle.width),
                     table=TrackTable.of_scene(scene))
    cv = KinematicPredictor("cv", 25, 0.2, sigma=np.full((25, 2), 1.0))
    log = loop.run_log(scene, scenario, ModelForecaster(cv, FeatureConfig(), fallback=cv), world)
    assert log.world == "idm" and len(log.steps) > 5
    trace = trace_of(log, scene, loop.params)
    assert trace.world == "idm"
    decisions = gap_decisions(log, scene, loop.params.planner())
    assert decisions.checked.any() and decisions.oracle_known.any(), "the oracle sees the realised futures"


def test_a_vehicle_brakes_for_the_rear_corner_of_an_ev_pulling_out_at_an_angle(
        scene: RecordingScene, scenario: Scenario) -> None:
    # the EV's centre clear of the follower's lane, its heading 0.3 rad: only its turned box reaches in
    idm = IdmWorld(scene, EV_SIZE)
    idm.reset(scenario, 0)
    now = idm.others()
    moving = np.flatnonzero((now.vs > 15.0) & (np.abs(now.d) < 6.0))
    follower = moving[np.argmin(now.s[moving])]
    track = int(now.track_id[follower])
    offset = 0.5 * (now.width[follower] + EV_SIZE[1]) + 0.3
    ev = np.array([now.s[follower] + 40.0, 0.0, now.d[follower] + offset, 0.0, 0.3, 0.0])
    path = np.repeat(ev[None], POINTS, axis=0)
    for _ in range(40):
        idm.advance(path)
        them = idm.others()
        mine = np.flatnonzero(them.track_id == track)
        if len(mine):
            assert them.s[mine[0]] + 0.5 * them.length[mine[0]] < ev[0], "it stops short of the EV's rear"
    assert len(mine) and them.vs[mine[0]] < 0.5
