"""The SUMO world rebuilds recordings of the calibrated driver population (a driver mix)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from povl.closed_loop.scenario_runner import ClosedLoopParams
from povl.closed_loop.scenarios import find_merge_scenarios, load_scene
from povl.closed_loop.sumo_world import SumoWorld, recording_spec
from povl.closed_loop.world import ReplayWorld
from povl.features import open_prepared, prepare
from povl.sim import RecordingSpec, generate_benchmark
from povl.sim.traffic import CALIBRATED_DRIVERS, DriverMix, TrafficSpec


def test_a_traffic_spec_with_a_driver_mix_survives_its_json_form() -> None:
    traffic = TrafficSpec(1200.0, 500.0, truck_share=0.2, drivers=CALIBRATED_DRIVERS)
    assert TrafficSpec.from_json(traffic.to_json()) == traffic
    assert TrafficSpec.from_json(TrafficSpec(900.0, 300.0).to_json()) == TrafficSpec(900.0, 300.0)
    assert DriverMix.from_json(DriverMix(seed=3).__dict__ | {"tau": [0.7, 1.1]}).tau == (0.7, 1.1)


@pytest.fixture(scope="module")
def calibrated_prepared(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 60-second recording of the short-merge site driven by the calibrated population, prepared."""
    root = tmp_path_factory.mktemp("calibrated")
    traffic = TrafficSpec(main_flow=1500.0, ramp_flow=900.0, drivers=CALIBRATED_DRIVERS)
    generate_benchmark(root / "data", [RecordingSpec(1, "short-merge", traffic, 60.0, 11, split="test")],
                       workers=1, progress=False)
    prepare(root / "data", root / "prepared", workers=1, progress=False)
    return root / "prepared"


def test_the_sumo_world_resimulates_a_calibrated_recording(calibrated_prepared: Path) -> None:
    manifest, recordings = open_prepared(calibrated_prepared)
    record = manifest["recordings"][0]
    spec = recording_spec(record)
    assert spec.traffic.drivers == CALIBRATED_DRIVERS
    scene = load_scene(recordings[0], record, 0.2)
    scenario = find_merge_scenarios(scene)[0]
    mpc = ClosedLoopParams().mpc
    world = SumoWorld(scene, spec, (mpc.vehicle.length, mpc.vehicle.width))
    try:
        world.reset(scenario, 0)
        recorded = ReplayWorld(scene)
        recorded.reset(scenario, 0)
        sumo, replay = world.others(), recorded.others()
    finally:
        world.close()
    assert len(replay) >= 5 and set(replay.track_id) <= set(sumo.track_id)
    order = np.argsort(sumo.track_id)
    same = order[np.searchsorted(sumo.track_id[order], replay.track_id)]
    assert np.abs(sumo.s[same] - replay.s).max() < 0.2
    # the recorded lateral offsets are smoothed, so a vehicle in mid lane change differs by tenths
    lateral = np.abs(sumo.d[same] - replay.d)
    assert np.quantile(lateral, 0.8) < 0.05 and lateral.max() < 0.5
