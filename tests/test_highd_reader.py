"""The highD reader on files written in exact highD layout: both driving directions."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from povl.data import HighdRoad, read_highd, read_recording
from tests.conftest import REPO

MAKE_HIGHD = REPO.parent / "shared" / "tools" / "make_highd.py"

UPPER = "9.00;12.75;16.50;20.25"
LOWER = "23.75;27.50;31.25;35.00"
TRACK_HEADER = (
    "frame,id,x,y,width,height,xVelocity,yVelocity,xAcceleration,yAcceleration,frontSightDistance,"
    "backSightDistance,dhw,thw,ttc,precedingXVelocity,precedingId,followingId,leftPrecedingId,"
    "leftAlongsideId,leftFollowingId,rightPrecedingId,rightAlongsideId,rightFollowingId,laneId"
)


ZEROS = ",".join(["0"] * 14)  # sight distances, dhw/thw/ttc and neighbour ids: unused by the reader


def write_highd(folder: Path) -> None:
    """Two vehicles: id 1 on the upper carriageway (driving -x), id 2 on the lower (+x)."""
    rows = []
    for k in range(3):
        # upper, lane 2 (slow lane, top): box corner x decreasing at 30 m/s, y 10.0
        rows.append(f"{k + 1},1,{300.0 - 1.2 * k:.2f},10.00,4.50,1.80,-30.00,0.50,-1.00,0.00,{ZEROS},2")
    for k in range(2):
        # lower, lane 8 (slow lane, bottom): a 12 m truck at 25 m/s, y 31.5 (centre 32.75)
        rows.append(f"{k + 1},2,{50.0 + 1.0 * k:.2f},31.50,12.00,2.50,25.00,-0.20,0.50,0.10,{ZEROS},8")
    (folder / "01_tracks.csv").write_text(TRACK_HEADER + "\n" + "\n".join(rows) + "\n")
    (folder / "01_tracksMeta.csv").write_text(
        "id,width,height,initialFrame,finalFrame,numFrames,class,drivingDirection,traveledDistance,"
        "minXVelocity,maxXVelocity,meanXVelocity,minDHW,minTHW,minTTC,numLaneChanges\n"
        "1,4.50,1.80,1,3,3,Car,1,2.4,30,30,30,-1,-1,-1,0\n"
        "2,12.00,2.50,1,2,2,Truck,2,1.0,25,25,25,-1,-1,-1,0\n"
    )
    (folder / "01_recordingMeta.csv").write_text(
        "id,frameRate,locationId,speedLimit,month,weekDay,startTime,duration,totalDrivenDistance,"
        "totalDrivenTime,numVehicles,numCars,numTrucks,upperLaneMarkings,lowerLaneMarkings\n"
        f"1,25,2,-1.00,09.2017,Tue,08:38,0.12,3.4,0.2,2,1,1,{UPPER},{LOWER}\n"
    )


def test_both_directions_are_brought_into_one_plus_x_frame(tmp_path: Path) -> None:
    write_highd(tmp_path)
    rec = read_recording(tmp_path / "01_tracks.csv")
    assert rec.source_format == "highd" and rec.frame_rate == 25.0 and rec.location_id == 2
    t = rec.tracks
    upper, lower = t[t["track_id"] == 1], t[t["track_id"] == 2]
    # lower carriageway: centre = corner + half box, y flipped (y up)
    np.testing.assert_allclose(lower["x"], [56.0, 57.0])
    np.testing.assert_allclose(lower["y"], [-32.75, -32.75])
    np.testing.assert_allclose(lower[["vx", "vy", "ax", "ay"]].iloc[0], [25.0, 0.2, 0.5, -0.1])
    # upper carriageway: turned half a turn, so it drives +x with its slow lane on the right
    x_span = 50.0 + (300.0 + 4.5)  # min corner x + max far edge
    np.testing.assert_allclose(upper["x"], x_span - (np.array([300.0, 298.8, 297.6]) + 2.25))
    np.testing.assert_allclose(upper["y"], 10.9)
    np.testing.assert_allclose(upper[["vx", "vy", "ax", "ay"]].iloc[0], [30.0, 0.5, 1.0, 0.0])
    assert (t["vx"] > 0).all()
    np.testing.assert_allclose(upper["heading"], np.arctan2(0.5, 30.0))
    np.testing.assert_allclose(upper["v_lon"], np.hypot(30.0, 0.5))
    np.testing.assert_allclose(upper["v_lat"], 0.0, atol=1e-12)
    assert list(t["direction"].drop_duplicates()) == [1, 2]
    assert dict(zip(rec.track_meta["track_id"], rec.track_meta["vehicle_class"], strict=True)) == {
        1: "car", 2: "truck"
    }
    np.testing.assert_allclose(rec.track_meta["length"], [4.5, 12.0])
    # markings ascend from the right road edge to the left one; each vehicle lies in its lane
    road = rec.road
    assert isinstance(road, HighdRoad)
    np.testing.assert_allclose(road.lane_markings[1], [9.0, 12.75, 16.5, 20.25])
    np.testing.assert_allclose(road.lane_markings[2], [-35.0, -31.25, -27.5, -23.75])
    assert road.lane_markings[1][0] < upper["y"].iloc[0] < road.lane_markings[1][1]  # slow lane
    assert road.lane_markings[2][0] < lower["y"].iloc[0] < road.lane_markings[2][1]  # slow lane


@pytest.mark.skipif(not MAKE_HIGHD.exists(), reason="shared/tools/make_highd.py is not beside the repository")
def test_a_sumo_highd_recording_reads_back_consistently(tmp_path: Path) -> None:
    subprocess.run(
        [sys.executable, str(MAKE_HIGHD), "--out", str(tmp_path), "--minutes", "0.5", "--veh-per-hour", "1500"],
        check=True, capture_output=True,
    )
    rec = read_highd(tmp_path / "01_tracks.csv")
    t = rec.tracks
    raw = pd.read_csv(tmp_path / "01_tracks.csv")
    assert len(t) == len(raw) and set(t["direction"]) == {1, 2}
    assert (t["vx"] > 0).all(), "both directions drive towards +x"
    for direction, lane_ids in ((1, (2, 3, 4)), (2, (8, 7, 6))):
        rows = t[t["direction"] == direction]
        markings = rec.road.lane_markings[direction]
        # laneId counts from the slow lane; in the common frame that is the lowest interval
        lane_index = np.searchsorted(markings, rows["y"].to_numpy()) - 1
        expected = np.select([rows["lane_id"] == lane for lane in lane_ids], [0, 1, 2], -1)
        assert (lane_index == expected).mean() > 0.99
