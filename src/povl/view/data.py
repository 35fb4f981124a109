"""What the viewer page shows, as compact arrays: the road, the vehicles per frame, forecasts, plans.

Everything is in the recording's frame as :func:`povl.data.read_recording` gives it (exiD: its
local frame; highD: both directions turned to drive towards +x, as the rest of the project has
them). Arrays travel as base64 of little-endian typed arrays (``{"dtype", "shape", "b64"}``), which
the page decodes into JavaScript typed arrays without parsing numbers one by one.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from povl.data import HighdRoad, Recording
from povl.errors import PovlInputError
from povl.online.forecast import source_frame
from povl.road.polyline import line_points
from povl.road.site_roads import ROLE_EXIT, ROLE_LANE, ROLE_MAIN, ROLE_SLIP, roads_of_site

ROLE_NAMES = {ROLE_MAIN: "main", ROLE_SLIP: "slip road", ROLE_LANE: "auxiliary lane", ROLE_EXIT: "off-ramp"}
PATH_STEP_M = 2.0  # spacing of the reference paths' drawn points [m]
HEADING_SCALE = 1e4  # heading travels as int16 of 1e-4 rad
SPEED_SCALE = 100.0  # speed travels as uint16 of cm/s


def packed(values: NDArray[Any], dtype: str) -> dict[str, Any]:
    """``values`` as ``{"dtype", "shape", "b64"}`` (little-endian ``dtype``: float32, int32, int16, uint16, uint8)."""
    array = np.ascontiguousarray(np.asarray(values).astype(np.dtype(dtype).newbyteorder("<")))
    return {"dtype": dtype, "shape": list(array.shape), "b64": base64.b64encode(array.tobytes()).decode("ascii")}


@dataclass(frozen=True)
class Window:
    """The frames shown: ``[first, last]`` of the recording, every ``every``-th one."""

    first: int
    last: int
    every: int


def road_geometry(recording: Recording) -> dict[str, Any]:
    """The road to draw: lanelets (left and right bound, role) for exiD, lane markings for highD, and the
    reference paths of the road models."""
    sites = roads_of_site(recording.road)
    paths = []
    for key, road in sites.roads.items():
        for index, path in enumerate(road.paths):
            s = np.arange(path.s_vertices[0], path.s_vertices[-1], PATH_STEP_M)
            x, y = path.to_cartesian(s, np.zeros_like(s))
            paths.append({"road": int(key), "path": index, "xy": packed(np.stack([x, y], axis=1), "float32")})
    out: dict[str, Any] = {"paths": paths, "lanelets": [], "markings": []}
    if isinstance(recording.road, HighdRoad):
        x = recording.tracks["x"].to_numpy()
        x0, x1 = (float(x.min()), float(x.max())) if len(x) else (0.0, 400.0)
        for direction, markings in sorted(recording.road.lane_markings.items()):
            ys = np.asarray(markings, float)
            out["markings"] += [{"direction": int(direction), "y": float(y), "x0": x0, "x1": x1,
                                 "edge": bool(i in (0, len(ys) - 1))} for i, y in enumerate(ys)]
        return out
    role = {int(r[0]): int(r[3]) for r in sites.lanelets}
    for lanelet in recording.road.lanelet_map.laneletLayer:
        left, right = line_points(lanelet.leftBound), line_points(lanelet.rightBound)
        out["lanelets"].append({
            "id": int(lanelet.id), "role": ROLE_NAMES.get(role.get(int(lanelet.id), -1), "not modelled"),
            "left": packed(left, "float32"), "right": packed(right, "float32"),
        })
    return out


def vehicle_frames(recording: Recording, window: Window) -> dict[str, Any]:
    """The vehicles of the frames in ``window``: per frame a slice (``offsets``) of rows holding each
    vehicle's track index, centre, heading, speed and lane (lanelet id, or highD's lane id)."""
    tracks = recording.tracks
    frame = tracks["frame"].to_numpy()
    keep = (frame >= window.first) & (frame <= window.last) & ((frame - window.first) % window.every == 0)
    rows = tracks[keep]
    rows = rows.iloc[np.argsort(rows["frame"].to_numpy(), kind="stable")]
    meta = recording.track_meta.reset_index(drop=True)
    index_of = pd.Series(np.arange(len(meta)), index=meta["track_id"].to_numpy())
    shown = np.arange(window.first, window.last + 1, window.every)
    offsets = np.searchsorted(rows["frame"].to_numpy(), np.append(shown, window.last + 1))
    speed = np.hypot(rows["vx"].to_numpy(), rows["vy"].to_numpy())
    lane = np.where(rows["lanelet_id"].to_numpy() >= 0, rows["lanelet_id"].to_numpy(), rows["lane_id"].to_numpy())
    return {
        "frames": packed(shown, "int32"),
        "offsets": packed(offsets, "int32"),
        "track": packed(index_of.reindex(rows["track_id"].to_numpy()).to_numpy(), "int32"),
        "x": packed(rows["x"].to_numpy(), "float32"),
        "y": packed(rows["y"].to_numpy(), "float32"),
        "heading": packed(np.round(np.angle(np.exp(1j * rows["heading"].to_numpy())) * HEADING_SCALE), "int16"),
        "speed": packed(np.clip(np.round(speed * SPEED_SCALE), 0, 65535), "uint16"),
        "lane": packed(lane, "int32"),
        "ids": packed(meta["track_id"].to_numpy(), "int32"),
        "length": packed(meta["length"].to_numpy(), "float32"),
        "width": packed(meta["width"].to_numpy(), "float32"),
        "classes": sorted(set(meta["vehicle_class"].astype(str))),
        "class_index": packed(pd.Categorical(meta["vehicle_class"].astype(str),
                                             categories=sorted(set(meta["vehicle_class"].astype(str)))).codes, "uint8"),
        "heading_scale": HEADING_SCALE, "speed_scale": SPEED_SCALE,
    }


def forecast_layers(path: Path, recording: Recording, window: Window, every_step: int, every_frame: int
                    ) -> list[dict[str, Any]]:
    """The layers of one ``povl predict`` file (:func:`forecast_layer`): one; a K-mode model's file gives
    its moment-matched forecast first, then one layer per mode with each forecast's probability."""
    import pyarrow.parquet as pq

    try:
        names = set(pq.read_schema(path).names)
    except (OSError, ValueError) as error:
        raise PovlInputError(f"{path}: not a forecast file of povl predict ({str(error).splitlines()[0]})") from None
    if "mode" not in names:
        return [forecast_layer(path, recording, window, every_step, every_frame)]
    modes = int(pd.read_parquet(path, columns=["mode"])["mode"].max()) + 1
    return [forecast_layer(path, recording, window, every_step, every_frame, mode=m) for m in range(-1, modes)]


def forecast_layer(path: Path, recording: Recording, window: Window, every_step: int, every_frame: int,
                   name: str | None = None, mode: int | None = None) -> dict[str, Any]:
    """One ``povl predict`` file's forecasts inside ``window``, every ``every_frame``-th frame from the
    window's first (a multiple of the window's step), every ``every_step``-th future step: means and
    covariances [m, m²] in the viewer's frame. With ``mode`` (a K-mode model's file) that mode's rows
    (-1: the moment-matched forecast) and each forecast's ``probability`` of it."""
    columns = ["track_id", "frame", "step", "x", "y", "cov_xx", "cov_xy", "cov_yy"]
    try:
        table = pd.read_parquet(path, columns=columns + (["mode", "probability"] if mode is not None else []))
    except (OSError, ValueError, KeyError) as error:
        raise PovlInputError(f"{path}: not a forecast file of povl predict ({str(error).splitlines()[0]})") from None
    meta = _file_meta(path)
    made_for = meta.get("recording_id")
    if made_for is not None and int(made_for) != recording.recording_id:
        raise PovlInputError(f"{path}: forecasts of recording {made_for}, not of recording {recording.recording_id}")
    name = name or str(Path(str(meta.get("predictor", path.stem))).name or path.stem)
    if mode is not None:
        table = table[table["mode"].to_numpy() == mode]
        name = f"{name} · mixture" if mode < 0 else f"{name} · mode {mode}"
    frame = table["frame"].to_numpy()
    step = table["step"].to_numpy()
    keep = ((frame >= window.first) & (frame <= window.last) & ((frame - window.first) % every_frame == 0)
            & (step % every_step == 0))
    table = table[keep].sort_values(["frame", "track_id", "step"], kind="stable")
    steps = np.unique(table["step"].to_numpy())
    n_steps = len(steps)
    if n_steps == 0:
        return {"name": name, "steps": [], "frame": packed(np.zeros(0), "int32"),
                "track": packed(np.zeros(0), "int32"), "mean": packed(np.zeros((0, 0, 2)), "float32"),
                "cov": packed(np.zeros((0, 0, 3)), "float32"),
                **({"probability": packed(np.zeros(0), "float32")} if mode is not None else {})}
    key = table["frame"].to_numpy().astype(np.int64) * (1 << 32) + table["track_id"].to_numpy()
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    complete = np.diff(np.r_[starts, len(key)]) == n_steps
    rows = (starts[complete][:, None] + np.arange(n_steps)[None, :]).ravel()
    table = table.iloc[rows]
    n = int(complete.sum())
    xy = table[["x", "y"]].to_numpy().reshape(n, n_steps, 2)
    cov = np.zeros((n, n_steps, 2, 2))
    cov[..., 0, 0] = table["cov_xx"].to_numpy().reshape(n, n_steps)
    cov[..., 0, 1] = cov[..., 1, 0] = table["cov_xy"].to_numpy().reshape(n, n_steps)
    cov[..., 1, 1] = table["cov_yy"].to_numpy().reshape(n, n_steps)
    firsts = table.iloc[::n_steps]
    if isinstance(recording.road, HighdRoad):  # the file is in highD's own frame: back into the project's
        direction = recording.track_meta.set_index("track_id")["direction"].reindex(firsts["track_id"]).to_numpy()
        xy, cov = source_frame(recording.road, direction, xy, cov)
    meta_ids = recording.track_meta["track_id"].to_numpy()
    order = np.argsort(meta_ids)
    track_index = order[np.searchsorted(meta_ids[order], firsts["track_id"].to_numpy())]
    return {
        "name": name,
        "steps": [int(s) for s in steps],
        "frame": packed(firsts["frame"].to_numpy(), "int32"),
        "track": packed(track_index, "int32"),
        "mean": packed(xy, "float32"),
        "cov": packed(np.stack([cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]], axis=-1), "float32"),
        **({"probability": packed(firsts["probability"].to_numpy(), "float32")} if mode is not None else {}),
    }


def _file_meta(path: Path) -> dict[str, Any]:
    """The ``povl`` metadata of a forecast file (:mod:`povl.online.forecast`; empty where it has none)."""
    import json

    import pyarrow.parquet as pq

    try:
        meta = json.loads(pq.read_schema(path).metadata[b"povl"])
    except (OSError, KeyError, TypeError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}


def plan_layers(path: Path, recording: Recording, frame_step: int) -> list[dict[str, Any]]:
    """The planning scenario of one per-step log (:mod:`povl.closed_loop.scenario_log`), one layer per forecaster:
    the EV's trace and box, its plan and the forecasts it used at each step, the step's metrics."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            log = {k: archive[k] for k in archive.files}
    except (OSError, ValueError) as error:
        raise PovlInputError(f"{path}: not a per-step log of povl plan --log-steps ({error})") from None
    if "scenario" not in log or "forecasters" not in log:
        raise PovlInputError(f"{path}: not a per-step log of povl plan --log-steps (no scenario)")
    recording_id, road_key, track_id, start_step = (int(v) for v in log["scenario"])
    if recording_id != recording.recording_id:
        raise PovlInputError(f"{path}: a scenario of recording {recording_id}, not of recording "
                             f"{recording.recording_id}")
    roads = roads_of_site(recording.road).roads
    if road_key not in roads:
        raise PovlInputError(f"{path}: road {road_key} is not one of the recording's")
    main = roads[road_key].main_path

    def to_xy(sd: NDArray[np.float64]) -> NDArray[np.float64]:
        flat = sd.reshape(-1, 2).astype(np.float64)
        x, y = main.to_cartesian(flat[:, 0], flat[:, 1])
        return np.stack([x, y], axis=1).reshape(sd.shape)

    layers = []
    ev_size = [float(v) for v in log["ev_size"]] if "ev_size" in log else _default_ev_size()
    for name in [str(n) for n in log["forecasters"]]:
        states = log[f"{name}/ev_states"]
        steps = len(log[f"{name}/controls"])
        heading = main.heading_at(states[:, 0]) + states[:, 4]
        plans = log[f"{name}/plans"][..., [0, 2]]
        forecast = log[f"{name}/forecast"]
        layers.append({
            "name": name, "world": str(log["world"]) if "world" in log else "replay",
            "track_id": track_id, "ev_size": ev_size,
            "frames": packed((start_step + np.arange(steps + 1)) * frame_step, "int32"),
            "ev": packed(to_xy(states[:, [0, 2]]), "float32"),
            "ev_heading": packed(heading, "float32"),
            "plan": packed(to_xy(np.nan_to_num(plans, nan=0.0)), "float32"),
            "forecast": packed(to_xy(forecast), "float32"),
            "forecast_track": packed(log[f"{name}/track_id"], "int32"),
            "metrics": {key: [None if not np.isfinite(v) else round(float(v), 3) for v in log[f"{name}/{key}"]]
                        for key in ("ttc_s", "plan_distance_m", "clearance_m")},
            "collision": [bool(v) for v in log[f"{name}/collision"]],
            "at_fault": [bool(v) for v in log[f"{name}/at_fault"]],
        })
    return layers


def _default_ev_size() -> list[float]:
    """The EV's length and width [m] for logs written before they were logged: the planner's vehicle's."""
    from povl.plan.vehicle import VehicleParams

    return [VehicleParams().length, VehicleParams().width]
