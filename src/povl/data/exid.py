"""Reader for exiD-format recordings (levelX): three CSVs per recording plus a lanelet2 map.

Layout (as the dataset ships, and as ``povl simulate`` writes it)::

    DATASET/data/NN_tracks.csv, NN_tracksMeta.csv, NN_recordingMeta.csv
    DATASET/maps/lanelet2/<locationId>_<name>.osm
    DATASET/maps/sites/<locationId>_<name>.yaml      (optional site description)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from povl.data.checks import (
    fail,
    first_of_multi,
    meta_in_tracks,
    near_extent,
    numeric,
    positive,
    read_csv,
    require_columns,
    tracks_in_meta,
    unique_track_frames,
)
from povl.data.lanelet_io import load_lanelet_map
from povl.data.recording import ExidRoad, Recording
from povl.errors import RecordingError

TRACK_FLOATS = (
    "xCenter", "yCenter", "heading", "width", "length", "xVelocity", "yVelocity",
    "xAcceleration", "yAcceleration", "lonVelocity", "latVelocity", "lonAcceleration", "latAcceleration",
)
TRACK_INTS = ("trackId", "frame")
META_COLUMNS = ("trackId", "initialFrame", "finalFrame", "numFrames", "width", "length", "class")
RECORDING_META_COLUMNS = ("recordingId", "locationId", "frameRate", "xUtmOrigin", "yUtmOrigin")
SIZES = {"length": "vehicle length", "width": "vehicle width"}


def sibling(tracks_path: Path, suffix: str) -> Path:
    """``NN_tracksMeta.csv`` etc. beside ``NN_tracks.csv``."""
    prefix = tracks_path.name.removesuffix("tracks.csv")
    return tracks_path.with_name(f"{prefix}{suffix}")


def find_map(tracks_path: Path, location_id: int) -> Path:
    """The location's map in ``../maps/lanelet2/`` relative to the recording's ``data`` folder."""
    folder = tracks_path.resolve().parent.parent / "maps" / "lanelet2"
    matches = sorted(folder.glob(f"{location_id}_*.osm")) if folder.is_dir() else []
    if not matches:
        raise RecordingError(f"{tracks_path}: no map for location {location_id} in {folder} (pass --map)")
    return matches[0]


def read_site(map_path: Path) -> dict | None:
    """The site description (YAML) kept beside a map as `../sites/<map name>.yaml`, or ``None``."""
    site_file = map_path.parent.parent / "sites" / f"{map_path.stem}.yaml"
    if not site_file.is_file():
        return None
    try:
        site = yaml.safe_load(site_file.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise RecordingError(f"{site_file}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(site, dict):
        raise RecordingError(f"{site_file}: a site description must be a mapping")
    return site


def map_extent(lanelet_map: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    """``((x_min, x_max), (y_min, y_max))`` [m] of the map's points, in the recording's local frame."""
    layer = lanelet_map.pointLayer
    points = np.fromiter(((p.x, p.y) for p in layer), dtype=np.dtype((np.float64, 2)), count=len(layer))
    low, high = points.min(axis=0), points.max(axis=0)
    return (float(low[0]), float(high[0])), (float(low[1]), float(high[1]))


def _check_positions(tracks: pd.DataFrame, lanelet_map: Any, map_file: Path, tracks_path: Path) -> None:
    x_extent, y_extent = map_extent(lanelet_map)
    near_extent(tracks["xCenter"].to_numpy(), x_extent, tracks_path, "xCenter", f"the extent in x of {map_file.name}")
    near_extent(tracks["yCenter"].to_numpy(), y_extent, tracks_path, "yCenter", f"the extent in y of {map_file.name}")


def read_exid(tracks_path: str | Path, map_path: str | Path | None = None) -> Recording:
    """Read one exiD-format recording and its lanelet2 map.

    Args:
        tracks_path: the ``NN_tracks.csv`` file; the meta files are found beside it.
        map_path: the lanelet2 map; by default ``<locationId>_*.osm`` in ``../maps/lanelet2``.

    Rows may come in any order; they are sorted by track, then frame.

    Raises:
        RecordingError: for any missing file or column, unparsable value, NaN, duplicate
            ``(trackId, frame)`` row, zero or negative vehicle length or width (tracks or meta),
            track without meta data, meta row without track rows, lanelet that is not in the map,
            or position more than 1 km outside the extent of the map's points.
    """
    tracks_path = Path(tracks_path)
    meta_path = sibling(tracks_path, "tracksMeta.csv")
    rec_path = sibling(tracks_path, "recordingMeta.csv")

    rec = read_csv(rec_path)
    require_columns(rec, RECORDING_META_COLUMNS, rec_path)
    numeric(rec, ("recordingId", "locationId"), rec_path, integer=True)
    numeric(rec, ("frameRate", "xUtmOrigin", "yUtmOrigin"), rec_path)
    frame_rate = float(rec["frameRate"].iloc[0])
    if frame_rate <= 0:
        raise fail(rec_path, f"frame rate must be positive, got {frame_rate}", 0, "frameRate")
    origin = (float(rec["xUtmOrigin"].iloc[0]), float(rec["yUtmOrigin"].iloc[0]))
    location_id = int(rec["locationId"].iloc[0])

    meta = read_csv(meta_path)
    require_columns(meta, META_COLUMNS, meta_path)
    numeric(meta, ("trackId", "initialFrame", "finalFrame", "numFrames"), meta_path, integer=True)
    numeric(meta, ("width", "length"), meta_path)
    positive(meta, SIZES, meta_path)
    dup = meta["trackId"].duplicated().to_numpy()
    if dup.any():
        raise fail(meta_path, f"duplicate trackId {meta['trackId'].iloc[int(np.argmax(dup))]}", int(np.argmax(dup)))

    tracks = read_csv(tracks_path)
    require_columns(tracks, (*TRACK_INTS, *TRACK_FLOATS, "laneletId"), tracks_path)
    numeric(tracks, TRACK_INTS, tracks_path, integer=True)
    numeric(tracks, TRACK_FLOATS, tracks_path)
    positive(tracks, SIZES, tracks_path)
    lanelet_id = first_of_multi(tracks, "laneletId", tracks_path)
    unique_track_frames(tracks, "trackId", "frame", tracks_path)
    track_ids = tracks["trackId"].to_numpy()
    tracks_in_meta(track_ids, meta["trackId"].to_numpy(), tracks_path, "trackId")
    meta_in_tracks(meta["trackId"].to_numpy(), track_ids, meta_path, "trackId", tracks_path)

    map_file = Path(map_path) if map_path is not None else find_map(tracks_path, location_id)
    lanelet_map = load_lanelet_map(map_file, origin)
    known_ids = np.fromiter((ll.id for ll in lanelet_map.laneletLayer), dtype=np.int64)
    unknown = ~np.isin(lanelet_id, known_ids)
    if unknown.any():
        row = int(np.argmax(unknown))
        raise fail(tracks_path, f"lanelet {lanelet_id[row]} is not in map {map_file.name}", row, "laneletId")
    _check_positions(tracks, lanelet_map, map_file, tracks_path)

    order = np.lexsort((tracks["frame"].to_numpy(), track_ids))
    out = pd.DataFrame(
        {
            "track_id": track_ids,
            "frame": tracks["frame"].to_numpy(),
            "x": tracks["xCenter"].to_numpy(),
            "y": tracks["yCenter"].to_numpy(),
            "heading": np.radians(tracks["heading"].to_numpy()),
            "vx": tracks["xVelocity"].to_numpy(),
            "vy": tracks["yVelocity"].to_numpy(),
            "ax": tracks["xAcceleration"].to_numpy(),
            "ay": tracks["yAcceleration"].to_numpy(),
            "v_lon": tracks["lonVelocity"].to_numpy(),
            "v_lat": tracks["latVelocity"].to_numpy(),
            "a_lon": tracks["lonAcceleration"].to_numpy(),
            "a_lat": tracks["latAcceleration"].to_numpy(),
            "length": tracks["length"].to_numpy(),
            "width": tracks["width"].to_numpy(),
            "lanelet_id": lanelet_id,
            "lane_id": np.full(len(tracks), -1, np.int64),
            "direction": np.zeros(len(tracks), np.int64),
        }
    ).iloc[order].reset_index(drop=True)
    track_meta = pd.DataFrame(
        {
            "track_id": meta["trackId"].to_numpy(),
            "vehicle_class": meta["class"].astype(str).str.lower().to_numpy(),
            "length": meta["length"].to_numpy(),
            "width": meta["width"].to_numpy(),
            "initial_frame": meta["initialFrame"].to_numpy(),
            "final_frame": meta["finalFrame"].to_numpy(),
            "num_frames": meta["numFrames"].to_numpy(),
            "direction": np.zeros(len(meta), np.int64),
        }
    )
    road = ExidRoad(lanelet_map, map_file, origin, read_site(map_file))
    return Recording(
        recording_id=int(rec["recordingId"].iloc[0]),
        location_id=location_id,
        frame_rate=frame_rate,
        tracks=out,
        track_meta=track_meta,
        road=road,
        source_format="exid",
        source_files=(tracks_path, meta_path, rec_path, map_file),
    )
