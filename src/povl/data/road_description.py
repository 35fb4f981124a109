"""A recording's road as plain JSON, so that it can be rebuilt without reading the recording again.

exiD: the lanelet2 map's path and the recording's UTM origin (the map and its site file are read
again); highD: the lane markings in the project's frame and the ``x`` the upper carriageway was
turned about (highD's frame depends on the tracks' extent, so it cannot be rebuilt from the meta
file alone).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from povl.data.exid import read_site
from povl.data.lanelet_io import load_lanelet_map
from povl.data.recording import ExidRoad, HighdRoad
from povl.errors import PovlInputError


def road_description(road: ExidRoad | HighdRoad) -> dict[str, Any]:
    """``road`` as JSON-ready values."""
    if isinstance(road, HighdRoad):
        return {"kind": "highd", "x_span": road.x_span,
                "lane_markings": {str(k): np.asarray(v, np.float64).tolist() for k, v in road.lane_markings.items()}}
    return {"kind": "exid", "map": str(road.map_path), "utm_origin": list(road.utm_origin)}


def road_of_description(description: dict[str, Any]) -> ExidRoad | HighdRoad:
    """The road of :func:`road_description` (exiD: its map and site file read again)."""
    kind = description.get("kind")
    if kind == "highd":
        markings = {int(k): np.asarray(v, np.float64) for k, v in description["lane_markings"].items()}
        return HighdRoad(markings, float(description["x_span"]))
    if kind == "exid":
        map_path = Path(description["map"])
        origin = (float(description["utm_origin"][0]), float(description["utm_origin"][1]))
        return ExidRoad(load_lanelet_map(map_path, origin), map_path, origin, read_site(map_path))
    raise PovlInputError(f"unknown road description kind {kind!r}")
