"""The one in-memory recording type that both readers (exiD, highD) produce."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

# Columns of ``Recording.tracks``; one row per track and frame, grouped by track, frames increasing.
TRACK_COLUMNS: dict[str, str] = {
    "track_id": "int64, track id of the source file",
    "frame": "int64, frame index at the recording's frame rate",
    "x": "float64 [m], centre x in the local frame",
    "y": "float64 [m], centre y in the local frame (y up, left of the x axis)",
    "heading": "float64 [rad], yaw, counter-clockwise from +x",
    "vx": "float64 [m/s]",
    "vy": "float64 [m/s]",
    "ax": "float64 [m/s^2]",
    "ay": "float64 [m/s^2]",
    "v_lon": "float64 [m/s], velocity along the heading",
    "v_lat": "float64 [m/s], velocity across the heading, left positive",
    "a_lon": "float64 [m/s^2], acceleration along the heading",
    "a_lat": "float64 [m/s^2], acceleration across the heading, left positive",
    "length": "float64 [m], vehicle length",
    "width": "float64 [m], vehicle width",
    "lanelet_id": "int64, exiD: the first laneletId of the row; highD: -1",
    "lane_id": "int64, highD: laneId; exiD: -1",
    "direction": "int64, highD: drivingDirection (1 upper, 2 lower); exiD: 0",
}

# Columns of ``Recording.track_meta``; one row per track.
TRACK_META_COLUMNS: dict[str, str] = {
    "track_id": "int64",
    "vehicle_class": "str, lower case (car, van, truck, bus, ...)",
    "length": "float64 [m]",
    "width": "float64 [m]",
    "initial_frame": "int64",
    "final_frame": "int64",
    "num_frames": "int64",
    "direction": "int64, as in tracks",
}


@dataclass(frozen=True)
class ExidRoad:
    """The road of an exiD-format recording.

    Attributes:
        lanelet_map: the lanelet2 ``LaneletMap`` in the recording's local frame (UTM minus origin).
        map_path: the ``.osm`` file it was read from.
        utm_origin: ``(xUtmOrigin, yUtmOrigin)`` [m].
        site: the parsed site description (YAML) where one was found, else ``None``.
    """

    lanelet_map: Any
    map_path: Path
    utm_origin: tuple[float, float]
    site: dict[str, Any] | None = None


@dataclass(frozen=True)
class HighdRoad:
    """The straight road of a highD recording.

    Attributes:
        lane_markings: per driving direction, the lane-marking ``y`` [m] in the recording's frame,
            ascending, i.e. from the right road edge to the left one in the driving direction.
        x_span: ``x`` [m] about which the upper carriageway was turned (``x' = x_span - x``), so
            that positions can be taken back to highD's own frame.
    """

    lane_markings: dict[int, np.ndarray]
    x_span: float = 0.0


@dataclass(frozen=True)
class Recording:
    """One drone recording: every vehicle's motion plus the road it drives on.

    Both driving directions of highD are in one frame in which all traffic drives towards +x.

    Attributes:
        recording_id: levelX ``recordingId``.
        location_id: levelX ``locationId``.
        frame_rate: frames per second [Hz].
        tracks: see :data:`TRACK_COLUMNS`.
        track_meta: see :data:`TRACK_META_COLUMNS`.
        road: :class:`ExidRoad` or :class:`HighdRoad`.
        source_format: ``exid`` or ``highd``.
        source_files: the files read.
    """

    recording_id: int
    location_id: int
    frame_rate: float
    tracks: pd.DataFrame
    track_meta: pd.DataFrame
    road: ExidRoad | HighdRoad
    source_format: Literal["exid", "highd"]
    source_files: tuple[Path, ...] = field(default_factory=tuple)

    @property
    def num_tracks(self) -> int:
        """Number of tracks."""
        return len(self.track_meta)

    @property
    def duration_s(self) -> float:
        """Time between the first and last frame [s]."""
        frames = self.tracks["frame"]
        return float(frames.max() - frames.min() + 1) / self.frame_rate if len(frames) else 0.0

    def summary(self) -> dict[str, Any]:
        """Counts for a quick look: tracks, rows, classes, duration and driving time."""
        classes = self.track_meta["vehicle_class"].value_counts().sort_index()
        return {
            "format": self.source_format,
            "recording_id": self.recording_id,
            "location_id": self.location_id,
            "frame_rate_hz": self.frame_rate,
            "tracks": self.num_tracks,
            "rows": len(self.tracks),
            "duration_s": round(self.duration_s, 2),
            "driving_hours": round(len(self.tracks) / self.frame_rate / 3600.0, 4),
            "classes": {str(k): int(v) for k, v in classes.items()},
        }
