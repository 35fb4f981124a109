"""Reader for highD-format recordings (levelX): ``NN_tracks.csv``, ``NN_tracksMeta.csv``, ``NN_recordingMeta.csv``.

highD gives the top-left corner of each bounding box in image coordinates (x to the right, y
down); ``drivingDirection`` 1 is the upper carriageway driving towards -x, 2 the lower one driving
towards +x. Both are brought into one right-handed frame (y up) in which all traffic drives
towards +x: the lower carriageway by flipping y, the upper one by turning it half a turn
(``x' = x_span - x``, ``y' = y``), which mirrors it into the lower one's driving direction while
keeping left and right. Boxes become centres.

highD ships no map, so positions are checked against what the files do say about the road: a
box's corner ``y`` may be at most 1 km (:data:`~povl.data.checks.POSITION_MARGIN_M`) outside the
span of both carriageways' lane markings, and its corner ``x`` at most 1 km outside the recorded
section, which starts at the image's left edge (``x = 0``) and is taken to be
:data:`SECTION_LENGTH_M` long (highD's images show about 420 m of road).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from povl.data.checks import (
    fail,
    meta_in_tracks,
    near_extent,
    numeric,
    positive,
    read_csv,
    require_columns,
    tracks_in_meta,
    unique_track_frames,
)
from povl.data.exid import sibling
from povl.data.recording import HighdRoad, Recording

TRACK_FLOATS = ("x", "y", "width", "height", "xVelocity", "yVelocity", "xAcceleration", "yAcceleration")
TRACK_INTS = ("frame", "id", "laneId")
META_COLUMNS = ("id", "width", "height", "initialFrame", "finalFrame", "numFrames", "class", "drivingDirection")
RECORDING_META_COLUMNS = ("id", "frameRate", "locationId", "upperLaneMarkings", "lowerLaneMarkings")
UPPER, LOWER = 1, 2
SIZES = {"width": "vehicle length (box extent along x)", "height": "vehicle width (box extent along y)"}
SECTION_LENGTH_M = 500.0  # assumed length [m] of the recorded section in x, from the image's left edge


def _markings(rec: pd.DataFrame, column: str, path: Path) -> np.ndarray:
    text = str(rec[column].iloc[0])
    try:
        values = np.array([float(v) for v in text.split(";") if v.strip()])
    except ValueError:
        raise fail(path, f"lane markings must be ';'-separated numbers, got {text[:40]!r}", 0, column) from None
    if len(values) < 2 or not np.isfinite(values).all():
        raise fail(path, "at least two finite lane markings are needed", 0, column)
    return np.sort(values)


def _check_positions(tracks: pd.DataFrame, markings: np.ndarray, path: Path) -> None:
    near_extent(tracks["x"].to_numpy(), (0.0, SECTION_LENGTH_M), path, "x", "the recorded section in x")
    near_extent(
        tracks["y"].to_numpy(), (float(markings.min()), float(markings.max())), path, "y",
        "the lane markings' span in y",
    )


def read_highd(tracks_path: str | Path) -> Recording:
    """Read one highD-format recording, both driving directions, into one +x-driving frame.

    Rows may come in any order; they are sorted by track, then frame.

    Raises:
        RecordingError: for any missing file or column, unparsable value, NaN, duplicate
            ``(id, frame)`` row, zero or negative box size (tracks or meta), track without meta
            data, meta row without track rows, unknown driving direction, or position far off the
            road (see the module docstring).
    """
    tracks_path = Path(tracks_path)
    meta_path = sibling(tracks_path, "tracksMeta.csv")
    rec_path = sibling(tracks_path, "recordingMeta.csv")

    rec = read_csv(rec_path)
    require_columns(rec, RECORDING_META_COLUMNS, rec_path)
    numeric(rec, ("id", "locationId"), rec_path, integer=True)
    numeric(rec, ("frameRate",), rec_path)
    frame_rate = float(rec["frameRate"].iloc[0])
    if frame_rate <= 0:
        raise fail(rec_path, f"frame rate must be positive, got {frame_rate}", 0, "frameRate")
    upper = _markings(rec, "upperLaneMarkings", rec_path)
    lower = _markings(rec, "lowerLaneMarkings", rec_path)

    meta = read_csv(meta_path)
    require_columns(meta, META_COLUMNS, meta_path)
    numeric(meta, ("id", "initialFrame", "finalFrame", "numFrames", "drivingDirection"), meta_path, integer=True)
    numeric(meta, ("width", "height"), meta_path)
    positive(meta, SIZES, meta_path)
    bad_dir = ~meta["drivingDirection"].isin([UPPER, LOWER]).to_numpy()
    if bad_dir.any():
        row = int(np.argmax(bad_dir))
        raise fail(meta_path, "drivingDirection must be 1 or 2", row, "drivingDirection")
    dup = meta["id"].duplicated().to_numpy()
    if dup.any():
        raise fail(meta_path, f"duplicate id {meta['id'].iloc[int(np.argmax(dup))]}", int(np.argmax(dup)))

    tracks = read_csv(tracks_path)
    require_columns(tracks, (*TRACK_INTS, *TRACK_FLOATS), tracks_path)
    numeric(tracks, TRACK_INTS, tracks_path, integer=True)
    numeric(tracks, TRACK_FLOATS, tracks_path)
    positive(tracks, SIZES, tracks_path)
    unique_track_frames(tracks, "id", "frame", tracks_path)
    ids = tracks["id"].to_numpy()
    tracks_in_meta(ids, meta["id"].to_numpy(), tracks_path, "id")
    meta_in_tracks(meta["id"].to_numpy(), ids, meta_path, "id", tracks_path)
    _check_positions(tracks, np.concatenate([upper, lower]), tracks_path)

    direction_of = pd.Series(meta["drivingDirection"].to_numpy(), index=meta["id"].to_numpy())
    direction = direction_of.reindex(ids).to_numpy()
    up = direction == UPPER
    box_length = tracks["width"].to_numpy()  # highD: 'width' is the extent along x
    box_width = tracks["height"].to_numpy()
    xc = tracks["x"].to_numpy() + 0.5 * box_length
    yc = tracks["y"].to_numpy() + 0.5 * box_width
    x_span = float(np.min(tracks["x"].to_numpy()) + np.max(tracks["x"].to_numpy() + box_length))
    sign_x = np.where(up, -1.0, 1.0)
    sign_y = np.where(up, 1.0, -1.0)
    x = np.where(up, x_span - xc, xc)
    y = sign_y * yc
    vx, vy = sign_x * tracks["xVelocity"].to_numpy(), sign_y * tracks["yVelocity"].to_numpy()
    ax, ay = sign_x * tracks["xAcceleration"].to_numpy(), sign_y * tracks["yAcceleration"].to_numpy()
    heading = np.arctan2(vy, vx)
    cos_h, sin_h = np.cos(heading), np.sin(heading)

    order = np.lexsort((tracks["frame"].to_numpy(), ids))
    out = pd.DataFrame(
        {
            "track_id": ids,
            "frame": tracks["frame"].to_numpy(),
            "x": x,
            "y": y,
            "heading": heading,
            "vx": vx,
            "vy": vy,
            "ax": ax,
            "ay": ay,
            "v_lon": vx * cos_h + vy * sin_h,
            "v_lat": -vx * sin_h + vy * cos_h,
            "a_lon": ax * cos_h + ay * sin_h,
            "a_lat": -ax * sin_h + ay * cos_h,
            "length": box_length,
            "width": box_width,
            "lanelet_id": np.full(len(tracks), -1, np.int64),
            "lane_id": tracks["laneId"].to_numpy(),
            "direction": direction,
        }
    ).iloc[order].reset_index(drop=True)
    track_meta = pd.DataFrame(
        {
            "track_id": meta["id"].to_numpy(),
            "vehicle_class": meta["class"].astype(str).str.lower().to_numpy(),
            "length": meta["width"].to_numpy(),
            "width": meta["height"].to_numpy(),
            "initial_frame": meta["initialFrame"].to_numpy(),
            "final_frame": meta["finalFrame"].to_numpy(),
            "num_frames": meta["numFrames"].to_numpy(),
            "direction": meta["drivingDirection"].to_numpy(),
        }
    )
    # lane markings in the new frame, ascending = from the right road edge to the left one
    road = HighdRoad({UPPER: upper, LOWER: np.sort(-lower)}, x_span)
    return Recording(
        recording_id=int(rec["id"].iloc[0]),
        location_id=int(rec["locationId"].iloc[0]),
        frame_rate=frame_rate,
        tracks=out,
        track_meta=track_meta,
        road=road,
        source_format="highd",
        source_files=(tracks_path, meta_path, rec_path),
    )
