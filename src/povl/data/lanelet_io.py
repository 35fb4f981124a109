"""Loading lanelet2 maps of levelX recordings into the recordings' local metric frame."""

from __future__ import annotations

from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import lanelet2
from lanelet2.core import BasicPoint3d

from povl.errors import RecordingError

UTM_ZONE_REFERENCE = (50.78, 6.08)  # a lat/lon in UTM zone 32N (the German levelX locations)


def utm_origin_to_gps(x_utm: float, y_utm: float) -> tuple[float, float]:
    """Latitude, longitude [deg] of the UTM (zone 32N) point ``(x_utm, y_utm)`` [m]."""
    absolute = lanelet2.projection.UtmProjector(lanelet2.io.Origin(*UTM_ZONE_REFERENCE), False, False)
    gps = absolute.reverse(BasicPoint3d(x_utm, y_utm, 0.0))
    return gps.lat, gps.lon


def local_projector(x_utm_origin: float, y_utm_origin: float) -> Any:
    """A projector whose local coordinates are UTM minus ``(xUtmOrigin, yUtmOrigin)``.

    levelX ``latLocation``/``lonLocation`` is only the location's approximate position; centring
    a projector there would not line the map up with the tracks.
    """
    return lanelet2.projection.UtmProjector(lanelet2.io.Origin(*utm_origin_to_gps(x_utm_origin, y_utm_origin)))


def load_lanelet_map(path: Path, utm_origin: tuple[float, float]) -> Any:
    """Read a lanelet2 ``.osm`` map into the local frame of ``utm_origin``.

    Uses ``lanelet2.io.loadRobust``, which tolerates what real maps contain (for instance a node
    and a way sharing one id); a file that does not parse, or holds no lanelet, is an error.
    """
    if not path.is_file():
        raise RecordingError(f"{path}: map file not found")
    return _load(path, local_projector(*utm_origin))


def map_centre(path: Path) -> tuple[float, float]:
    """Mean latitude, longitude [deg] of the nodes of an ``.osm`` file."""
    if not path.is_file():
        raise RecordingError(f"{path}: map file not found")
    lat = lon = 0.0
    count = 0
    try:
        for _, element in ElementTree.iterparse(path):
            if element.tag == "node" and "lat" in element.attrib:
                lat += float(element.attrib["lat"])
                lon += float(element.attrib["lon"])
                count += 1
            element.clear()
    except (ElementTree.ParseError, ValueError) as exc:
        raise RecordingError(f"{path}: not a readable lanelet2 map ({exc})") from None
    if count == 0:
        raise RecordingError(f"{path}: the map holds no nodes")
    return lat / count, lon / count


def load_lanelet_map_centred(path: Path) -> Any:
    """Read a lanelet2 map into a metric frame centred on its own nodes (for a map without recording)."""
    lat, lon = map_centre(path)
    return _load(path, lanelet2.projection.UtmProjector(lanelet2.io.Origin(lat, lon)))


def _load(path: Path, projector: Any) -> Any:
    try:
        lanelet_map, _errors = lanelet2.io.loadRobust(str(path), projector)
    except RuntimeError as exc:
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else "unreadable"
        raise RecordingError(f"{path}: not a readable lanelet2 map ({message})") from None
    if len(lanelet_map.laneletLayer) == 0:
        raise RecordingError(f"{path}: the map holds no lanelets")
    return lanelet_map
