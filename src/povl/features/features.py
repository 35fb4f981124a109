"""The 38 input features of every target vehicle at every step of a scene.

| # | feature | unit |
|---|---|---|
| 0 | lateral position in the lane, from the lane's right boundary | m |
| 1, 2 | lateral and longitudinal velocity in the associated path's frame | m/s |
| 3, 4 | lateral and longitudinal acceleration in that frame | m/s^2 |
| 5-24 | (ds, dd) of the 10 surrounding vehicles to the target, main frame | m |
| 25 | width of the target's lane | m |
| 26, 27 | type (0-3) of the lane to the right and to the left | - |
| 28-37 | existence flag of each of the 10 surrounding-vehicle slots (1 real, 0 ghost) | - |

Features 0-27 are the paper's. A missing surrounding vehicle, or one beyond the perception range,
is a ghost at (+-400 m, lane offset x 3.5 m) as in the paper; the flags (feature version 2) say
which slots are ghosts, so that normalisation and the model can use real vehicles only.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from povl.features.config import EXISTS_COLUMNS, N_FEATURES, SURROUNDING_SLOTS, FeatureConfig
from povl.features.scene import Scene
from povl.features.surrounding import surrounding_rows
from povl.road import PATH_MAIN


def _path_heading(scene: Scene) -> NDArray[np.float64]:
    """Heading [rad] of each row's associated path at its position."""
    heading = scene.road.main_path.heading_at(scene.s_main)
    for path_id, path in enumerate(scene.road.paths[1:], start=1):
        rows = scene.path == path_id
        if rows.any():
            heading[rows] = path.heading_at(scene.s_slip[rows])
    return heading


def compute_features(scene: Scene, config: FeatureConfig) -> NDArray[np.float32]:
    """``(N, 38)`` float32 features of every row of ``scene`` as the target vehicle."""
    road = scene.road
    n = len(scene)
    out = np.zeros((n, N_FEATURES), dtype=np.float64)

    # where a vehicle on a slip road or off-ramp is beside the carriageway it is off the main
    # frame's lanes: its lane is the ramp road, measured in the ramp's frame
    off_lanes = (scene.path != PATH_MAIN) & (scene.d_main < road.slot_right_d(np.zeros(n, np.int64), scene.s_main))
    ramp_width = road.path_width()[scene.path]  # NaN on the main path
    lateral = scene.d_main - road.slot_right_d(scene.slot, scene.s_main)
    lateral[off_lanes] = scene.d_slip[off_lanes] + 0.5 * ramp_width[off_lanes]
    width = road.slot_width(scene.slot, scene.s_main)
    width[off_lanes] = ramp_width[off_lanes]
    out[:, 0] = lateral
    theta = _path_heading(scene)
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    out[:, 1] = -scene.vx * sin_t + scene.vy * cos_t
    out[:, 2] = scene.vx * cos_t + scene.vy * sin_t
    out[:, 3] = -scene.ax * sin_t + scene.ay * cos_t
    out[:, 4] = scene.ax * cos_t + scene.ay * sin_t

    sv = surrounding_rows(scene.step, scene.slot, scene.s_main, road.n_slots)
    for column, (lane_offset, ahead, _) in enumerate(SURROUNDING_SLOTS):
        rows = sv[:, column]
        has = rows >= 0
        r = np.where(has, rows, 0)
        ds = scene.s_main[r] - scene.s_main
        dd = scene.d_main[r] - scene.d_main
        ghost = ~has | (np.abs(ds) > config.perception_range_m)
        out[:, 5 + 2 * column] = np.where(ghost, config.ghost_ds_m if ahead else -config.ghost_ds_m, ds)
        out[:, 6 + 2 * column] = np.where(ghost, lane_offset * config.ghost_dd_m, dd)
        out[:, EXISTS_COLUMNS[column]] = ~ghost

    out[:, 25] = width
    out[:, 26] = road.slot_type(scene.slot - 1, scene.s_main)
    out[:, 27] = road.slot_type(scene.slot + 1, scene.s_main)
    return out.astype(np.float32)

