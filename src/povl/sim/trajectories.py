"""From SUMO's lane positions to smooth, physical vehicle trajectories in the recorded area.

SUMO's FCD ``x, y`` cannot be used as they are: on a curved edge every lane has the same length,
so a lane change jumps by decimetres, and the sublane model changes lateral speed instantly and
lets vehicles queued at the end of the acceleration lane slide sideways at standstill. Instead,
``(lane, pos, posLat)`` is mapped onto the site's own road geometry (the main carriageway's
Frenet frame), the longitudinal position is smoothed over time and the lateral offset over
*distance travelled* (so lateral motion is bounded by the distance driven), and velocities,
accelerations and headings are derived from the resulting positions by finite differences.

SUMO's position is the vehicle's front bumper, and its back is on the lane ``length`` behind it;
the recording's reference point is the centre, as in highD and exiD. A vehicle's back is therefore
where its front was ``length`` metres of travel earlier, and its centre is midway between the two
(:func:`centres_of_fronts`), which is also what SUMO's angle (front minus back) points along.

Every SUMO lane takes part through its own shape in the main frame
(:class:`povl.sim.network.LaneGeometry`): the main lanes, the acceleration, weaving or
deceleration lane, the slip road and the off-ramp (which leaves at a moderate angle, so its
``d`` is a function of ``s``), and the junction-internal lanes between them.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from povl.sim.network import SiteNetwork
from povl.sim.sites import AnySite
from povl.sim.traffic import STEP_LENGTH_S, vehicle_classes
from povl.trackops import cumulative_max, distance_average, gradient, moving_average, track_bounds

LONGITUDINAL_HALF_WINDOW = 3  # frames, three passes: a Gaussian of sigma ~0.11 s
LATERAL_HALF_WIDTH_M = 10.0  # metres of travel, two passes
HEADING_MIN_SPEED = 0.5  # m/s: below this the heading is held from the last motion


def _fill_heading(heading: np.ndarray, valid: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Forward-fill, then back-fill, invalid headings within each track; NaN where a track has none."""
    idx = np.arange(len(heading))
    fwd = np.maximum.accumulate(np.where(valid, idx, -1))
    out = np.where(fwd >= first, heading[np.maximum(fwd, 0)], np.nan)
    rev_valid = np.where(valid, idx, len(heading))[::-1]
    bwd = np.minimum.accumulate(rev_valid)[::-1]
    back = np.where(bwd <= last, heading[np.minimum(bwd, len(heading) - 1)], np.nan)
    return np.where(np.isnan(out), back, out)


def _heading(vx: np.ndarray, vy: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """Direction of motion [rad] of velocities ``vx, vy`` [m/s], held through standstill; NaN for a
    track that never moves."""
    moving = np.hypot(vx, vy) >= HEADING_MIN_SPEED
    return _fill_heading(np.arctan2(vy, vx), moving, first, last)


def local_linear_distance_smooth(
    values: np.ndarray, travelled: np.ndarray, first: np.ndarray, last: np.ndarray, half_width: float
) -> np.ndarray:
    """Local linear fit of ``values`` against distance ``travelled`` over ``[-half_width, +half_width]`` [m].

    Away from a track's ends the window is symmetric and the fit is the plain distance-weighted
    average of :func:`povl.trackops.distance_average`. Near the ends that function shrinks its
    window symmetrically to nothing, so a vehicle standing until the end of the simulation
    (stuck at the end of the acceleration lane, or queued) follows SUMO's sideways slides at
    standstill. Here the window is cut at the track's first and last position instead, and a
    straight line fitted over it (least squares in distance) is evaluated at the row, which
    keeps the estimate unbiased where ``values`` change with distance (a slip road bending
    away) although the window is one-sided. Lateral motion stays bounded by distance
    travelled: rows at the same position get the same value. ``travelled`` must be
    non-decreasing within a track.
    """
    n = len(values)
    if n == 0:
        return values.copy()
    idx = np.arange(n)
    ds = np.diff(travelled, prepend=travelled[:1])
    ds[first == idx] = 0.0
    local = np.cumsum(ds)
    local = local - local[first]  # distance from the track's first row [m]
    gap = np.where(first == idx, 4.0 * half_width + 1.0, 0.0)  # keeps tracks apart on one coordinate
    coord = np.cumsum(ds + gap)
    lo = np.maximum(coord - half_width, coord[first])
    hi = np.minimum(coord + half_width, coord[last])

    def window(integrand: np.ndarray) -> np.ndarray:
        """Trapezoid integral of ``integrand`` over distance between ``lo`` and ``hi`` of each row."""
        total = np.cumsum(0.5 * (integrand + np.roll(integrand, 1)) * ds)
        return np.interp(hi, coord, total) - np.interp(lo, coord, total)

    # moments about each row's own position, all with the same rule, so a line is fitted exactly
    m0 = hi - lo
    i1, i2 = window(local), window(local * local)
    m1 = i1 - local * m0
    m2 = i2 - 2.0 * local * i1 + local * local * m0
    s0 = window(values)
    s1 = window(values * local) - local * s0
    det = m0 * m2 - m1 * m1
    fit = (m2 * s0 - m1 * s1) / np.where(det > 0.0, det, 1.0)
    return np.where((m0 > 1e-3) & (det > 1e-9 * np.maximum(m0, 1.0) ** 4), fit, values)


def centres_of_fronts(
    x_front: np.ndarray, y_front: np.ndarray, length: np.ndarray, first: np.ndarray, heading_at_start: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Each row's vehicle centre ``(x, y)`` [m]: midway between its front and its back, the point its
    front passed ``length`` [m] of travel earlier.

    Args:
        x_front, y_front: ``(N,)`` front-bumper positions [m], grouped by track and sorted by time.
        length: ``(N,)`` vehicle lengths [m].
        first: ``(N,)`` each row's track's first row index.
        heading_at_start: ``(N,)`` [rad] the direction a row's back continues in before its track's
            first position (used while the vehicle has travelled less than its length).
    """
    n = len(x_front)
    if n == 0:
        return x_front.copy(), y_front.copy()
    idx = np.arange(n)
    step = np.hypot(np.diff(x_front, prepend=x_front[:1]), np.diff(y_front, prepend=y_front[:1]))
    start_row = first == idx
    step[start_row] = 0.0
    # one coordinate for all tracks, kept apart by more than any vehicle's length; it stands still
    # while a vehicle does (np.interp takes such repeated values as they are)
    travelled = np.cumsum(step + np.where(start_row, 2.0 * float(length.max()) + 1.0, 0.0))
    back = travelled - length
    start = travelled[first]
    behind_start = np.maximum(start - back, 0.0)  # [m] of the back still before the first position
    x_back = np.interp(np.maximum(back, start), travelled, x_front)
    y_back = np.interp(np.maximum(back, start), travelled, y_front)
    x_back -= behind_start * np.cos(heading_at_start)
    y_back -= behind_start * np.sin(heading_at_start)
    return 0.5 * (x_front + x_back), 0.5 * (y_front + y_back)


def build_tracks(
    fcd: pd.DataFrame, network: SiteNetwork, site: AnySite, duration_frames: int, local_linear_lateral: bool = False
) -> pd.DataFrame:
    """Trajectories of every vehicle while it is inside ``site.view`` during frames ``[0, duration_frames)``.

    Args:
        fcd: rows of :func:`povl.sim.fcd.read_fcd`, grouped by vehicle and sorted by frame.
        local_linear_lateral: smooth the lateral offset with :func:`local_linear_distance_smooth`
            instead of the symmetric, shrinking window (off: the default benchmark's trajectories).

    Returns:
        One row per vehicle and frame, grouped by ``track_id`` (0.. in order of appearance) and
        sorted by frame, with ``s, d`` [m] (main frame), ``x, y`` [m] (the centre), ``heading`` [rad],
        ``vx, vy`` [m/s], ``ax, ay`` [m/s^2], ``v_lon, v_lat`` [m/s], ``a_lon, a_lat`` [m/s^2],
        ``length, width`` [m], ``vehicle_class`` and the SUMO ``lane``.
    """
    main = site.main_path()
    n = len(fcd)
    s = np.empty(n)
    d = np.empty(n)
    lane_codes, lane_names = pd.factorize(fcd["lane"], sort=False)
    pos = fcd["pos"].to_numpy()
    pos_lat = fcd["pos_lat"].to_numpy()
    for code, lane_id in enumerate(lane_names):
        rows = lane_codes == code
        s[rows], d[rows] = network.lanes[lane_id].frenet(pos[rows], pos_lat[rows])

    vehicle_codes, _ = pd.factorize(fcd["vehicle"], sort=False)
    first, last = track_bounds(vehicle_codes)
    for _ in range(3):
        s = moving_average(s, first, last, LONGITUDINAL_HALF_WINDOW)
    s = cumulative_max(s, first)
    lateral = local_linear_distance_smooth if local_linear_lateral else distance_average
    for _ in range(2):
        d = lateral(d, s, first, last, LATERAL_HALF_WIDTH_M)

    classes = vehicle_classes()
    vtype = fcd["vtype"].to_numpy()
    type_codes, type_names = pd.factorize(vtype)
    cls = np.array([classes[t][0] for t in type_names], dtype=object)[type_codes]
    length = np.array([classes[t][1] for t in type_names])[type_codes]
    width = np.array([classes[t][2] for t in type_names])[type_codes]

    x_front, y_front = main.to_cartesian(s, d)
    front_vx, front_vy = gradient(x_front, first, last, STEP_LENGTH_S), gradient(y_front, first, last, STEP_LENGTH_S)
    start_heading = _heading(front_vx, front_vy, first, last)[first]
    start_heading = np.where(np.isnan(start_heading), main.heading_at(s[first]), start_heading)
    x, y = centres_of_fronts(x_front, y_front, length, first, start_heading)
    s, d = main.to_frenet(x, y)
    vx, vy = gradient(x, first, last, STEP_LENGTH_S), gradient(y, first, last, STEP_LENGTH_S)
    ax, ay = gradient(vx, first, last, STEP_LENGTH_S), gradient(vy, first, last, STEP_LENGTH_S)
    heading = _heading(vx, vy, first, last)
    heading = np.where(np.isnan(heading), main.heading_at(s), heading)
    cos_h, sin_h = np.cos(heading), np.sin(heading)

    tracks = pd.DataFrame(
        {
            "vehicle": fcd["vehicle"].to_numpy(),
            "frame": fcd["frame"].to_numpy(),
            "lane": fcd["lane"].to_numpy(),
            "s": s, "d": d, "x": x, "y": y, "heading": heading,
            "vx": vx, "vy": vy, "ax": ax, "ay": ay,
            "v_lon": vx * cos_h + vy * sin_h, "v_lat": -vx * sin_h + vy * cos_h,
            "a_lon": ax * cos_h + ay * sin_h, "a_lat": -ax * sin_h + ay * cos_h,
            "length": length, "width": width, "vehicle_class": cls,
        }
    )
    frame = fcd["frame"].to_numpy()
    in_view = (s >= site.view[0]) & (s <= site.view[1]) & (frame >= 0) & (frame < duration_frames)
    tracks = tracks[in_view]
    order = tracks.groupby("vehicle", sort=False)["frame"].transform("min")
    tracks = tracks.assign(_first=order).sort_values(["_first", "vehicle", "frame"], kind="stable")
    track_codes, _ = pd.factorize(tracks["vehicle"], sort=False)
    tracks.insert(0, "track_id", track_codes.astype(np.int64))
    return tracks.drop(columns="_first").reset_index(drop=True)
