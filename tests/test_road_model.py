"""The road model derived from lanelet2 maps (with and without a site file) and from highD markings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from povl.data import read_exid
from povl.road import (
    LANE_EXPECT_MERGING,
    LANE_MERGE,
    LANE_NONE,
    LANE_NORMAL,
    derive_site_lanelets,
    road_from_markings,
    road_from_site,
    site_lanelets_from_description,
)
from povl.sim import SITES
from tests.conftest import SHORT_SPECS


@pytest.mark.parametrize("spec", SHORT_SPECS, ids=list(SITES))
def test_road_model_of_every_generated_site(short_dataset: Path, spec) -> None:
    recording = read_exid(short_dataset / "data" / f"{spec.recording_id:02d}_tracks.csv")
    site = SITES[spec.site]
    named = site_lanelets_from_description(recording.road.site)
    derived = derive_site_lanelets(recording.road.lanelet_map)
    assert derived == named, "the map alone gives the same lanes as the site file names"
    (road,) = road_from_site(recording.road.lanelet_map, named)
    assert [r.kind for r in road.ramps] == ["entry"]
    assert road.n_slots == site.n_main_lanes + 1
    # lanes are the site's widths wherever they exist; boundaries ordered right to left
    assert np.all(np.diff(road.boundaries, axis=0) >= -1e-9)
    s = np.array([-100.0, 50.0, site.acceleration_length - 20.0, road.ramps[0].lane_range[1] + 20.0])
    for slot in range(1, road.n_slots):
        np.testing.assert_allclose(road.slot_width(np.full(4, slot), s), site.lane_width, atol=0.01)
    np.testing.assert_allclose(road.ramps[0].lane_range[0], 0.0, atol=0.05)
    np.testing.assert_allclose(road.slot_width(np.zeros(1, int), np.array([50.0])), site.lane_width, atol=0.01)
    assert road.slot_width(np.zeros(1, int), np.array([road.ramps[0].lane_range[1] + 5.0]))[0] < 1e-6
    # lane types along the road, seen by a vehicle in each slot
    types = {slot: road.slot_type(np.full(4, slot), s).tolist() for slot in range(road.n_slots + 1)}
    assert types[0] == [LANE_MERGE, LANE_MERGE, LANE_MERGE, LANE_NONE]
    assert types[1] == [LANE_EXPECT_MERGING] * 3 + [LANE_NORMAL]
    assert types[road.n_slots] == [LANE_NONE] * 4
    # the slip path's origin is where the merge lane starts, level with the main path's origin
    x0, y0 = road.ramps[0].path.to_cartesian(0.0, 0.0)
    s0, d0 = road.main_path.to_frenet(x0, y0)
    np.testing.assert_allclose([s0, d0], [0.0, -site.lane_width / 2], atol=0.05)
    np.testing.assert_allclose(road.ramps[0].width, site.lane_width, atol=0.01)


def test_highd_road_from_markings() -> None:
    road = road_from_markings(np.array([-35.0, -31.25, -27.5, -23.75]))
    s, d = road.main_path.to_frenet(np.array([12.0, 40.0]), np.array([-33.0, -24.0]))
    np.testing.assert_allclose(s, [12.0, 40.0])
    np.testing.assert_allclose(d, [2.0, 11.0])
    assert road.slot_of(s, d).tolist() == [1, 3]
    assert road.slot_type(np.array([0, 1, 4]), s[:1].repeat(3)).tolist() == [LANE_NONE, LANE_NORMAL, LANE_NONE]
    assert road.ramps == [] and road.paths == [road.main_path]
