"""Running SUMO for one recording and reading its floating-car data (FCD)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from povl.errors import SimulationError
from povl.sim.sumo_tools import run_sumo_tool
from povl.sim.traffic import STEP_LENGTH_S, WARMUP_S

FCD_ATTRIBUTES = ("angle", "speed", "pos", "lane", "posLat", "type")
# simulated beyond both ends of the recording so that smoothing windows never shrink there
EDGE_MARGIN_S = 4.0


def simulation_options(
    net_file: Path, route_file: Path, seed: int, lane_width: float, ballistic: bool = False,
    remove_stuck_s: float | None = None,
) -> list[str]:
    """SUMO's options for a recording of a site, without its end and outputs: 25 Hz, the sublane model.

    Each lane is split into four sublanes, so that sublane borders fall on the lane markings.
    ``ballistic`` selects SUMO's ballistic position update, which SUMO needs (and would switch
    to by itself) as soon as a driver's ``actionStepLength`` exceeds the simulation step.
    ``remove_stuck_s`` [s]: a vehicle that has waited this long on a lane that ends on a fast road
    (SUMO's ``--time-to-teleport.highways``; the acceleration lane, a lane drop) is removed, where
    it would otherwise wait, blocking the lane beside it, for ever (a merge deadlock); nobody is
    ever teleported. The co-simulation (:mod:`povl.closed_loop.sumo_world`) starts SUMO with the same
    options, so that it re-simulates the recording exactly.
    """
    update = ["--step-method.ballistic", "true"] if ballistic else []
    if remove_stuck_s is not None:
        update += ["--time-to-teleport.highways", f"{remove_stuck_s:g}", "--time-to-teleport.remove", "true"]
    return [
        "--net-file", str(net_file), "--route-files", str(route_file),
        "--step-length", f"{STEP_LENGTH_S}", "--lateral-resolution", f"{lane_width / 4.0:.4f}",
        *update,
        "--seed", str(seed), "--begin", "0",
        "--time-to-teleport", "-1", "--collision.action", "warn",
        "--no-step-log", "true", "--no-warnings", "true",
    ]


def run_simulation(
    net_file: Path, route_file: Path, duration_s: float, seed: int, lane_width: float, workdir: Path,
    ballistic: bool = False, remove_stuck_s: float | None = None,
) -> Path:
    """Simulate warm-up plus ``duration_s`` (:func:`simulation_options`) in ``workdir``; return the FCD parquet."""
    fcd = workdir / "fcd.parquet"
    run_sumo_tool(
        "sumo",
        [
            *simulation_options(Path(net_file.name), Path(route_file.name), seed, lane_width, ballistic,
                                remove_stuck_s),
            "--end", f"{WARMUP_S + duration_s + EDGE_MARGIN_S:.2f}",
            "--fcd-output", fcd.name, "--fcd-output.attributes", ",".join(FCD_ATTRIBUTES),
            "--device.fcd.begin", f"{WARMUP_S - EDGE_MARGIN_S:.2f}",
        ],
        cwd=workdir,
    )
    return fcd


def read_fcd(fcd: Path) -> pd.DataFrame:
    """FCD rows from ``EDGE_MARGIN_S`` before the end of warm-up, sorted by vehicle and time.

    Returns columns ``vehicle`` (str), ``frame`` (int, 0 at the end of warm-up, negative in the
    margin before it), ``lane`` (str),
    ``pos`` [m], ``pos_lat`` [m, left positive], ``speed`` [m/s], ``vtype`` (str).
    """
    table = pq.read_table(fcd)
    df = table.to_pandas()
    df = df[df["vehicle_id"].notna()]  # SUMO writes a null id for steps without vehicles
    if df.empty:
        raise SimulationError("SUMO produced no vehicles (demand too low or duration too short)")
    frame = np.rint((df["timestep_time"].to_numpy() - WARMUP_S) / STEP_LENGTH_S).astype(np.int64)
    out = pd.DataFrame(
        {
            "vehicle": df["vehicle_id"].astype(str).to_numpy(),
            "frame": frame,
            "lane": df["vehicle_lane"].astype(str).to_numpy(),
            "pos": df["vehicle_pos"].to_numpy(np.float64),
            "pos_lat": df["vehicle_posLat"].to_numpy(np.float64),
            "speed": df["vehicle_speed"].to_numpy(np.float64),
            "vtype": df["vehicle_type"].astype(str).to_numpy(),
        }
    )
    return out.sort_values(["vehicle", "frame"], kind="stable").reset_index(drop=True)
