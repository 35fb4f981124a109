"""Which lanelet(s) each vehicle is on, with the exiD lanelet columns that go with them.

A row's first lanelet is the one containing its centre; a second one is listed (``;``-separated,
as exiD does) when the vehicle's lateral extent reaches into a neighbouring lanelet, for example
while it straddles a lane marking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from povl.sim.site_map import FRAME_EXIT, FRAME_MAIN, FRAME_RAMP, SiteMap

MIN_OVERLAP_M = 0.1


@dataclass
class LaneletColumns:
    """Per-row lanelet values; ``*_2`` are NaN / -1 where the vehicle spans one lanelet only.

    Attributes:
        lanelet_id, lanelet_id_2: lanelet ids.
        lat_offset, lat_offset_2: lateral offset [m] of the centre from the lanelet's centre line.
        lon_pos, lon_pos_2: longitudinal position [m] along the lanelet.
        length, length_2: lanelet length [m].
        width, width_2: lane width [m] at the vehicle.
    """

    lanelet_id: np.ndarray
    lanelet_id_2: np.ndarray
    lat_offset: np.ndarray
    lat_offset_2: np.ndarray
    lon_pos: np.ndarray
    lon_pos_2: np.ndarray
    length: np.ndarray
    length_2: np.ndarray
    width: np.ndarray
    width_2: np.ndarray


def locate_lanelets(
    x: np.ndarray, y: np.ndarray, s: np.ndarray, d: np.ndarray, vehicle_width: np.ndarray, site_map: SiteMap
) -> LaneletColumns:
    """Lanelet columns for vehicles with centres ``(x, y)``, main-frame ``(s, d)`` and widths [m], all ``(N,)``."""
    n = len(x)
    main_right = np.full(n, np.inf)
    for fp in site_map.footprints:
        if fp.frame == FRAME_MAIN:
            rows = (s >= fp.s0) & (s <= fp.s1)
            main_right[rows] = np.minimum(main_right[rows], np.interp(s[rows], fp.s_right, fp.d_right))
    beyond = d < main_right + 0.5
    frames = {FRAME_MAIN: (s, d)}
    # a ramp's frame only where a vehicle can be on that ramp: the slip road before s = 0 (main
    # frame), the off-ramp from where it leaves the auxiliary lane
    for name, path, candidates in (
        (FRAME_RAMP, site_map.ramp_path, s < 1.0),
        (FRAME_EXIT, site_map.exit_path, s > site_map.exit_s - 1.0),
    ):
        if path is None:
            continue
        rows = np.flatnonzero(candidates & beyond)
        along = np.full(n, np.nan)
        across = np.full(n, np.nan)
        along[rows], across[rows] = path.to_frenet(x[rows], y[rows])
        frames[name] = (along, across)

    out = LaneletColumns(
        *(np.full(n, -1, np.int64) if i < 2 else np.full(n, np.nan) for i in range(10))
    )
    gap = np.full(n, np.inf)
    nearest = np.full(n, -1)
    near_vals = np.full((n, 4), np.nan)
    half = vehicle_width / 2.0
    for fp in site_map.footprints:
        fs, fd = frames[fp.frame]
        rows = np.flatnonzero((fs >= fp.s0) & (fs <= fp.s1))
        if len(rows) == 0:
            continue
        ss, dd = fs[rows], fd[rows]
        right = np.interp(ss, fp.s_right, fp.d_right)
        left = np.interp(ss, fp.s_left, fp.d_left)
        vals = np.stack([dd - 0.5 * (left + right), ss - fp.s0, np.full(len(rows), fp.length), left - right], 1)
        inside = (dd >= right) & (dd <= left) & (out.lanelet_id[rows] < 0)
        hit = rows[inside]
        out.lanelet_id[hit] = fp.lanelet_id
        out.lat_offset[hit], out.lon_pos[hit], out.length[hit], out.width[hit] = vals[inside].T
        overlap = np.minimum(dd + half[rows], left) - np.maximum(dd - half[rows], right)
        spans = (~inside) & (overlap > MIN_OVERLAP_M) & (out.lanelet_id_2[rows] < 0)
        spans &= out.lanelet_id[rows] != fp.lanelet_id
        hit2 = rows[spans]
        out.lanelet_id_2[hit2] = fp.lanelet_id
        out.lat_offset_2[hit2], out.lon_pos_2[hit2], out.length_2[hit2], out.width_2[hit2] = vals[spans].T
        dist = np.maximum(np.maximum(right - dd, dd - left), 0.0)
        closer = dist < gap[rows]
        gap[rows[closer]] = dist[closer]
        nearest[rows[closer]] = fp.lanelet_id
        near_vals[rows[closer]] = vals[closer]
    # a centre on no lanelet (e.g. in the gore) takes the nearest one
    orphan = out.lanelet_id < 0
    out.lanelet_id[orphan] = nearest[orphan]
    out.lat_offset[orphan], out.lon_pos[orphan], out.length[orphan], out.width[orphan] = near_vals[orphan].T
    same = out.lanelet_id_2 == out.lanelet_id
    out.lanelet_id_2[same] = -1
    for name in ("lat_offset_2", "lon_pos_2", "length_2", "width_2"):
        getattr(out, name)[out.lanelet_id_2 < 0] = np.nan
    return out
