"""Hand-built recordings: vehicles placed by a test, wrapped in the reader's Recording type."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from povl.data import TRACK_COLUMNS, Recording


def recording_from_vehicles(
    vehicles: Sequence[dict[str, float]], road, frame_rate: float = 25.0, source_format: str = "highd"
) -> Recording:
    """A one-frame recording (frame 0) of ``vehicles``: dicts with x, y, vx, vy (ax, ay, direction)."""
    rows = []
    for track_id, v in enumerate(vehicles, start=1):
        heading = float(np.arctan2(v["vy"], v["vx"]))
        rows.append({
            "track_id": track_id, "frame": 0, "x": v["x"], "y": v["y"], "heading": heading,
            "vx": v["vx"], "vy": v["vy"], "ax": v.get("ax", 0.0), "ay": v.get("ay", 0.0),
            "v_lon": float(np.hypot(v["vx"], v["vy"])), "v_lat": 0.0, "a_lon": 0.0, "a_lat": 0.0,
            "length": 4.5, "width": 1.8, "lanelet_id": -1, "lane_id": -1,
            "direction": int(v.get("direction", 2 if source_format == "highd" else 0)),
        })
    tracks = pd.DataFrame(rows, columns=list(TRACK_COLUMNS))
    meta = pd.DataFrame({
        "track_id": tracks["track_id"], "vehicle_class": "car", "length": 4.5, "width": 1.8,
        "initial_frame": 0, "final_frame": 0, "num_frames": 1, "direction": tracks["direction"],
    })
    return Recording(1, 1, frame_rate, tracks, meta, road, source_format)  # type: ignore[arg-type]
