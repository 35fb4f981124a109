"""``povl view``: a recording, its forecasts and planning scenarios in one self-contained HTML page."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from povl.atomic import write_text_atomic
from povl.data import read_recording
from povl.errors import PovlInputError
from povl.view.data import Window, forecast_layers, plan_layers, road_geometry, vehicle_frames
from povl.view.page import render_page

VIEW_RATE_HZ = 5.0  # frames shown per second of recording by default: the rate forecasts are made at
FORECAST_RATE_HZ = 1.0  # forecasts kept per second of recording by default


def build_view(tracks_path: Path, out: Path, forecasts: Sequence[Path] = (), plan_logs: Sequence[Path] = (),
               start_s: float | None = None, end_s: float | None = None, rate_hz: float = VIEW_RATE_HZ,
               forecast_every: int = 5, forecast_rate_hz: float = FORECAST_RATE_HZ) -> dict[str, Any]:
    """Write the viewer page of one recording to ``out``; return its summary (frames, vehicles, bytes).

    Args:
        tracks_path: the recording (exiD or highD ``NN_tracks.csv``).
        forecasts: ``povl predict`` files of this recording, one layer each (a K-mode model's: its
            moment-matched forecast and one layer per mode, drawn fainter the less probable).
        plan_logs: per-step logs of ``povl plan --log-steps`` for scenarios of this recording.
        start_s, end_s: the time window shown [s from the recording's first frame] (default: all).
        rate_hz: frames shown per second (the recording's frames are decimated to it).
        forecast_every: every how many future steps a forecast is drawn (5: each second).
        forecast_rate_hz: forecasts kept per second of recording (each is shown until the next); the
            page's size is mostly theirs: 1 Hz keeps a 20-minute recording with one model near 13 MB.
    """
    recording = read_recording(tracks_path)
    frames = recording.tracks["frame"].to_numpy()
    if len(frames) == 0:
        raise PovlInputError(f"{tracks_path}: the recording has no rows")
    every = max(1, round(recording.frame_rate / rate_hz))
    first_frame, last_frame = int(frames.min()), int(frames.max())
    first = first_frame if start_s is None else first_frame + round(start_s * recording.frame_rate)
    last = last_frame if end_s is None else min(last_frame, first_frame + round(end_s * recording.frame_rate))
    first = -(-first // every) * every  # on the sample grid, where forecasts are made
    if first > last:
        raise PovlInputError(f"{tracks_path}: the window [{start_s}, {end_s}] s holds no frame of the recording")
    window = Window(first, last, every)
    frame_step = max(1, round(recording.frame_rate / VIEW_RATE_HZ))
    hold = max(every, round(recording.frame_rate / forecast_rate_hz) // every * every)
    payload = {
        "meta": {"recording_id": recording.recording_id, "format": recording.source_format,
                 "frame_rate": recording.frame_rate, "every": every, "forecast_hold": hold,
                 "source": str(tracks_path)},
        "road": road_geometry(recording),
        "vehicles": vehicle_frames(recording, window),
        "forecasts": [layer for f in forecasts
                      for layer in forecast_layers(Path(f), recording, window, forecast_every, hold)],
        "plans": [layer for log in plan_logs for layer in plan_layers(Path(log), recording, frame_step)],
    }
    page = render_page(payload, f"povl view · recording {recording.recording_id} ({recording.source_format})")
    write_text_atomic(out, page)
    return {"out": str(out), "frames": len(range(first, last + 1, every)), "vehicles": recording.num_tracks,
            "forecast_layers": len(payload["forecasts"]), "plan_layers": len(payload["plans"]),
            "bytes": len(page.encode("utf-8"))}
