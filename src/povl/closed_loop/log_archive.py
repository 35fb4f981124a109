"""The per-step log a study writes with ``--log-steps``: a float32 summary of each :class:`ScenarioTrace`.

One compressed NumPy archive per scenario (``log/r<rec>_k<road>_t<track>_s<start>.npz``; read it
with ``numpy.load(path, allow_pickle=False)``), keys ``<forecaster>/<name>``, with ``K`` closed-loop
steps, ``H`` horizon steps and the ``LOG_VEHICLES`` perceived vehicles nearest to the EV (padded):

| name | shape, type | meaning |
|---|---|---|
| ``ev_states`` | ``(K + 1, 6)`` float64 | EV ``[s, u, d, v, psi, psi_dot]`` (SI units), main Frenet frame |
| ``controls`` | ``(K, 2)`` float64 | applied force [N] and steering [rad] |
| ``plans`` | ``(K, H + 1, 6)`` float32 | the planned states of each step (the fail-safe's rollout where it acted) |
| ``track_id`` | ``(K, V)`` int64 | perceived vehicles nearest first, -1 for padding |
| ``position`` | ``(K, V, 2)`` float32 | their ``(s, d)`` [m] at the step, as the world had them |
| ``size`` | ``(K, V, 2)`` float32 | their length and width [m] |
| ``forecast`` | ``(K, V, H, 2)`` float32 | the forecast ``(s, d)`` [m] the planner received |
| ``ttc_s``, ``plan_distance_m``, ``clearance_m`` | ``(K,)`` float64 | the step's metrics (``ScenarioTrace``) |
| ``collision``, ``at_fault``, ``failsafe`` | ``(K,)`` bool | contact after the step, the EV's fault, fail-safe |

Archive-level keys: ``ev_size`` (float64 ``[length, width]`` [m] of the EV),
``scenario`` (int64 ``[recording_id, road_key, track_id, start_step]``),
``forecasters`` (unicode names), ``dt`` (float, the step [s]), ``world`` (unicode: ``replay`` or
``sumo``; in the SUMO world track ids of vehicles that were not in the recording at the start are
new ones, above the recording's).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from povl.atomic import atomic_path
from povl.closed_loop.scenario_log import log_name
from povl.closed_loop.scenarios import RecordingScene, Scenario
from povl.closed_loop.scoring import ScenarioTrace
from povl.plan.vehicle import VehicleParams

LOG_VEHICLES = 12


def trace_arrays(trace: ScenarioTrace) -> dict[str, np.ndarray]:
    """The log's arrays of one recorded trace (``ClosedLoop.run(..., record=True)``)."""
    steps, v = len(trace.controls), LOG_VEHICLES
    horizon = trace.plans[0].shape[0] - 1 if trace.plans else 0
    track_id = np.full((steps, v), -1, np.int64)
    position = np.full((steps, v, 2), np.nan, np.float32)
    size = np.full((steps, v, 2), np.nan, np.float32)
    forecast = np.full((steps, v, horizon, 2), np.nan, np.float32)
    for k, (seen, predicted) in enumerate(zip(trace.perceived, trace.predictions, strict=True)):
        n = min(len(seen), v)
        track_id[k, :n] = seen.track_id[:n]
        position[k, :n] = np.stack([seen.s[:n], seen.d[:n]], axis=1)
        size[k, :n] = np.stack([seen.length[:n], seen.width[:n]], axis=1)
        forecast[k, :n] = predicted[:n]
    return {
        "ev_states": trace.states, "controls": trace.controls,
        "plans": np.asarray(trace.plans, np.float32).reshape(steps, horizon + 1, -1),
        "track_id": track_id, "position": position, "size": size, "forecast": forecast,
        "ttc_s": trace.ttc, "plan_distance_m": trace.plan_distance, "clearance_m": trace.clearance,
        "collision": trace.collision, "at_fault": trace.at_fault, "failsafe": trace.failsafe,
    }


def write_log(folder: Path, scene: RecordingScene, scenario: Scenario, traces: list[ScenarioTrace],
              ev_size: tuple[float, float] | None = None) -> Path:
    """Write one scenario's log (every forecaster's trace) atomically; returns its path. ``ev_size``: the
    EV's length and width [m] (default: the planner's vehicle's)."""
    folder.mkdir(parents=True, exist_ok=True)
    if ev_size is None:
        ev_size = (VehicleParams().length, VehicleParams().width)
    arrays: dict[str, np.ndarray] = {
        "ev_size": np.array(ev_size, np.float64),
        "scenario": np.array([scenario.recording_id, scenario.road_key, scenario.track_id, scenario.start_step]),
        "forecasters": np.array([t.forecaster for t in traces]),
        "dt": np.array(scene.dt),
        "world": np.array(traces[0].world if traces else "replay"),
    }
    for trace in traces:
        arrays.update({f"{trace.forecaster}/{k}": v for k, v in trace_arrays(trace).items()})
    path = folder / log_name(scenario)
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    return path
