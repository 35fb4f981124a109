"""Reading highD and exiD recordings into one :class:`Recording` type, with schema validation."""

from pathlib import Path

from povl.data.checks import read_csv
from povl.data.exid import read_exid
from povl.data.highd import read_highd
from povl.data.recording import TRACK_COLUMNS, TRACK_META_COLUMNS, ExidRoad, HighdRoad, Recording
from povl.errors import RecordingError


def detect_format(tracks_path: str | Path) -> str:
    """``exid`` or ``highd``, from the header of a ``NN_tracks.csv`` file."""
    path = Path(tracks_path)
    if not path.is_file():
        raise RecordingError(f"{path}: file not found")
    if path.stat().st_size == 0:
        raise RecordingError(f"{path}: file is empty")
    with open(path, encoding="utf-8", errors="replace") as handle:
        header = {name.strip().strip('"') for name in handle.readline().split(",")}
    if "xCenter" in header:
        return "exid"
    if {"x", "laneId"} <= header:
        return "highd"
    raise RecordingError(f"{path}: neither an exiD nor a highD tracks file (header: {sorted(header)[:6]})")


def read_recording(tracks_path: str | Path, map_path: str | Path | None = None) -> Recording:
    """Read an exiD- or highD-format recording, whichever ``tracks_path`` is."""
    if detect_format(tracks_path) == "exid":
        return read_exid(tracks_path, map_path)
    return read_highd(tracks_path)


__all__ = [
    "TRACK_COLUMNS",
    "TRACK_META_COLUMNS",
    "ExidRoad",
    "HighdRoad",
    "Recording",
    "RecordingError",
    "detect_format",
    "read_csv",
    "read_exid",
    "read_highd",
    "read_recording",
]
