"""Writing a simulated recording in the exiD (levelX) format: three CSVs, a lanelet2 map, a site file.

Optionally (:class:`povl.data.tracking_noise.TrackingNoise`, off by default) the positions carry a tracking-like error
before they are written, as a drone tracker's do.
"""

from __future__ import annotations

from pathlib import Path

import lanelet2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import yaml
from lanelet2.core import BasicPoint3d

from povl.atomic import atomic_path, write_text_atomic
from povl.data.lanelet_io import local_projector
from povl.data.tracking_noise import TrackingNoise, perturb_tracks
from povl.road import ReferencePath
from povl.sim.lanelet_location import LaneletColumns
from povl.sim.site_map import SiteMap
from povl.sim.sites import AnySite
from povl.sim.traffic import FRAME_RATE


def add_tracking_noise(tracks: pd.DataFrame, main: ReferencePath, noise: TrackingNoise) -> pd.DataFrame:
    """``tracks`` (of :func:`povl.sim.trajectories.build_tracks`, tracks numbered 0..T-1) with the
    position error of ``noise`` (:func:`povl.data.tracking_noise.perturb_tracks`); ``s, d`` follow
    the positions (main frame)."""
    out = perturb_tracks(tracks, noise, FRAME_RATE, tracks["track_id"].to_numpy())
    s, d = main.to_frenet(out["x"].to_numpy(), out["y"].to_numpy())
    return out.assign(s=s, d=d)


def site_projector(site: AnySite) -> lanelet2.projection.UtmProjector:
    """Projector whose local coordinates are UTM minus the site's UTM origin (as the reader uses)."""
    return local_projector(*site.utm_origin)


def map_file_name(site: AnySite) -> str:
    """``<locationId>_<name>.osm``."""
    return f"{site.location_id}_{site.name}.osm"


def write_map(site: AnySite, site_map: SiteMap, dataset_dir: Path) -> tuple[Path, Path]:
    """Write the lanelet2 map (lat/lon) and the site description (YAML); return both paths."""
    path = dataset_dir / "maps" / "lanelet2" / map_file_name(site)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{np.random.default_rng().integers(1 << 30)}.osm")
    try:
        errors = lanelet2.io.writeRobust(str(tmp), site_map.lanelet_map, site_projector(site))
        if errors:
            raise RuntimeError(f"lanelet2 could not write {path.name}: {errors[0]}")
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    site_file = dataset_dir / "maps" / "sites" / f"{site.location_id}_{site.name}.yaml"
    write_text_atomic(site_file, yaml.safe_dump(site_map.description(site), sort_keys=False))
    return path, site_file


def _numbers(values: np.ndarray, decimals: int) -> pa.Array:
    return pc.cast(pa.array(np.round(values, decimals)), pa.string())


def _multi(first: np.ndarray, second: np.ndarray, decimals: int | None) -> pa.Array:
    """``"a"`` or ``"a;b"`` per row (``second`` NaN or negative means absent)."""
    if decimals is None:
        a, b = pc.cast(pa.array(first), pa.string()), pc.cast(pa.array(second), pa.string())
        present = second >= 0
    else:
        a, b = _numbers(first, decimals), _numbers(np.nan_to_num(second), decimals)
        present = np.isfinite(second)
    joined = pc.binary_join_element_wise(a, b, ";")
    return pc.if_else(pa.array(present), joined, a)


def _write_csv(table: pa.Table, path: Path) -> None:
    """CSV as levelX writes it: a plain header, no quoting."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            handle.write((",".join(table.column_names) + "\n").encode())
            pacsv.write_csv(table, handle, pacsv.WriteOptions(include_header=False, quoting_style="none"))


def write_recording(
    tracks: pd.DataFrame,
    lanelets: LaneletColumns,
    site: AnySite,
    recording_id: int,
    duration_frames: int,
    dataset_dir: Path,
) -> list[Path]:
    """Write ``NN_tracks.csv``, ``NN_tracksMeta.csv`` and ``NN_recordingMeta.csv`` under ``data/``."""
    data_dir = dataset_dir / "data"
    data_dir.mkdir(parents=True, exist_ok=True)
    nn = f"{recording_id:02d}"
    track_id = tracks["track_id"].to_numpy()
    frame = tracks["frame"].to_numpy()
    first_frame = tracks.groupby("track_id", sort=True)["frame"].transform("min").to_numpy()
    heading_deg = np.mod(np.degrees(tracks["heading"].to_numpy()), 360.0)
    cols: dict[str, pa.Array] = {
        "recordingId": pa.array(np.full(len(tracks), recording_id)),
        "trackId": pa.array(track_id),
        "frame": pa.array(frame),
        "trackLifetime": pa.array(frame - first_frame),
    }
    for name, column, decimals in (
        ("xCenter", "x", 4), ("yCenter", "y", 4), ("heading", None, 4),
        ("width", "width", 2), ("length", "length", 2),
        ("xVelocity", "vx", 4), ("yVelocity", "vy", 4), ("xAcceleration", "ax", 4), ("yAcceleration", "ay", 4),
        ("lonVelocity", "v_lon", 4), ("latVelocity", "v_lat", 4),
        ("lonAcceleration", "a_lon", 4), ("latAcceleration", "a_lat", 4),
    ):
        values = heading_deg if column is None else tracks[column].to_numpy()
        cols[name] = pa.array(np.round(values, decimals))
    cols["laneletId"] = _multi(lanelets.lanelet_id, lanelets.lanelet_id_2, None)
    cols["latLaneCenterOffset"] = _multi(lanelets.lat_offset, lanelets.lat_offset_2, 3)
    cols["lonLaneletPos"] = _multi(lanelets.lon_pos, lanelets.lon_pos_2, 3)
    cols["laneletLength"] = _multi(lanelets.length, lanelets.length_2, 3)
    cols["laneWidth"] = _multi(lanelets.width, lanelets.width_2, 3)
    tracks_path = data_dir / f"{nn}_tracks.csv"
    _write_csv(pa.table(cols), tracks_path)

    grouped = tracks.groupby("track_id", sort=True)
    meta = pa.table(
        {
            "recordingId": pa.array(np.full(grouped.ngroups, recording_id)),
            "trackId": pa.array(grouped.size().index.to_numpy()),
            "initialFrame": pa.array(grouped["frame"].min().to_numpy()),
            "finalFrame": pa.array(grouped["frame"].max().to_numpy()),
            "numFrames": pa.array(grouped.size().to_numpy()),
            "width": pa.array(grouped["width"].first().to_numpy()),
            "length": pa.array(grouped["length"].first().to_numpy()),
            "class": pa.array(grouped["vehicle_class"].first().astype(str).to_numpy()),
        }
    )
    meta_path = data_dir / f"{nn}_tracksMeta.csv"
    _write_csv(meta, meta_path)

    location = site_projector(site).reverse(BasicPoint3d(*site.location_offset, 0.0))
    recording_meta = pa.table(
        {
            "recordingId": [recording_id],
            "locationId": [site.location_id],
            "frameRate": [FRAME_RATE],
            "speedLimit": [round(site.speed_limit, 3)],
            "weekday": ["Tuesday"],
            "startTime": [8 + recording_id % 9],
            "duration": [round(duration_frames / FRAME_RATE, 2)],
            "numTracks": [grouped.ngroups],
            "numVehicles": [grouped.ngroups],
            "numVRUs": [0],
            "latLocation": [round(location.lat, 4)],
            "lonLocation": [round(location.lon, 4)],
            "xUtmOrigin": [site.utm_origin[0]],
            "yUtmOrigin": [site.utm_origin[1]],
        }
    )
    rec_path = data_dir / f"{nn}_recordingMeta.csv"
    _write_csv(recording_meta, rec_path)
    return [tracks_path, meta_path, rec_path]
