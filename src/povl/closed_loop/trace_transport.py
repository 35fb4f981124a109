"""A :class:`ScenarioTrace` as a NumPy archive and back (no pickle): how a forked run hands its trace to
the parent process (:mod:`povl.closed_loop.forked_runs`)."""

from __future__ import annotations

import io
import json
from dataclasses import asdict, fields
from typing import Any

import numpy as np

from povl.closed_loop.scenarios import Scenario
from povl.closed_loop.scoring import ScenarioTrace
from povl.closed_loop.world import Snapshot
from povl.data.vehicle_states import VehicleStates

SCALARS = ("forecaster", "merged", "merge_step", "recorded_merged", "density", "commit_step",
           "lag_gap_s", "world", "lag_decel_max", "lag_drac_max", "merge_pet_s",
           "executed_cost")
PER_STEP_LISTS = ("plans", "predictions", "perceived")
SNAPSHOT_ARRAYS = ("s", "d", "vs", "vd", "rows")
STATE_ARRAYS = ("track_id", "kinematics", "length", "width", "lanelet_id")


def _json(value: Any) -> Any:
    return value.item() if isinstance(value, np.generic) else value


def trace_bytes(trace: ScenarioTrace, carried: dict[str, Any]) -> bytes:
    """``trace`` and the world's ``carried`` values (plain JSON) as the bytes of an ``.npz`` archive."""
    meta = {"scenario": asdict(trace.scenario), "carried": carried,
            **{name: _json(getattr(trace, name)) for name in SCALARS}}
    arrays: dict[str, np.ndarray] = {"meta": np.array(json.dumps(meta))}
    for f in fields(trace):
        if f.name not in ("scenario", *SCALARS, *PER_STEP_LISTS):
            arrays[f.name] = np.asarray(getattr(trace, f.name))
    arrays["plans"] = np.asarray(trace.plans, np.float64)
    arrays["predictions_count"] = np.array([len(p) for p in trace.predictions], np.int64)
    if trace.predictions:
        arrays["predictions"] = np.concatenate(trace.predictions)
    arrays["perceived_count"] = np.array([len(s) for s in trace.perceived], np.int64)
    if trace.perceived:
        for name in SNAPSHOT_ARRAYS:
            arrays[f"perceived_{name}"] = np.concatenate([getattr(s, name) for s in trace.perceived])
        for name in STATE_ARRAYS:
            arrays[f"perceived_{name}"] = np.concatenate([getattr(s.states, name) for s in trace.perceived])
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def error_bytes(error: BaseException) -> bytes:
    """An error of the run as the bytes of an ``.npz`` archive (its type's name and its message)."""
    buffer = io.BytesIO()
    np.savez(buffer, error=np.array(json.dumps({"type": type(error).__name__, "message": str(error)})))
    return buffer.getvalue()


def read_trace(payload: bytes) -> tuple[ScenarioTrace | dict[str, str], dict[str, Any]]:
    """The trace and carried values of :func:`trace_bytes`, or the error of :func:`error_bytes` (with
    no carried values)."""
    with np.load(io.BytesIO(payload), allow_pickle=False) as archive:
        if "error" in archive.files:
            return json.loads(str(archive["error"])), {}
        data = {name: archive[name] for name in archive.files}
    meta = json.loads(str(data.pop("meta")))
    plans = list(data.pop("plans"))
    predictions = np.split(data.pop("predictions", np.zeros((0, 0, 2))), np.cumsum(data.pop("predictions_count"))[:-1])
    counts = data.pop("perceived_count")
    perceived = []
    if len(counts):
        cuts = np.cumsum(counts)[:-1]
        parts = {name: np.split(data.pop(f"perceived_{name}"), cuts) for name in (*SNAPSHOT_ARRAYS, *STATE_ARRAYS)}
        for k in range(len(counts)):
            states = VehicleStates(*(parts[name][k] for name in STATE_ARRAYS))
            perceived.append(Snapshot(states, *(parts[name][k] for name in SNAPSHOT_ARRAYS)))
    trace = ScenarioTrace(scenario=Scenario(**meta["scenario"]), plans=plans,
                          predictions=list(predictions) if len(counts) else [], perceived=perceived,
                          **{name: meta[name] for name in SCALARS}, **data)
    return trace, meta["carried"]
