"""The study's tables as numbers: per-step and per-scenario rows, Table II, the outcome summary and the
merges per density stratum."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from povl.closed_loop.scoring import ScenarioTrace
from povl.study.comparisons import (
    COMFORT_ACCEL,
    COMFORT_JERK,
    DRAC_CONFLICT,
    STANDING_SPEED,
    TET_TTC_S,
    TTC_BOUND_S,
    lag_stratum,
)

DISTANCE_BINS_M = (3.0, 5.0, 7.0, 10.0, 20.0, 30.0, 50.0)
DENSITY_BINS = (10.0, 25.0)  # main lane 1's vehicles per km: free, medium, dense
SLACK_USED_M = 0.05  # a constraint's slack above this [m] counts as used
METRICS = (("ittc", "iTTC [1/s]"), ("jerk", "jerk [m/s³]"), ("force_kN", "force [kN]"))
# the paper's (CV - POVL) / CV [%] of iTTC, jerk and force, over all steps and within 3 m
PAPER_IMPROVEMENT_PERCENT = {"ittc": (9.15, 19.18), "jerk": (1.02, 19.78), "force_kN": (4.80, 13.20)}


def summarise_trace(trace: ScenarioTrace, dt: float, ttc_horizon_s: float, recently_observed: bool
                    ) -> dict[str, Any]:
    """The per-step metrics and the outcome of one trace (control steps of ``dt`` [s], times to collision
    looked for up to ``ttc_horizon_s``; ``recently_observed``: its scenario's stratum,
    :mod:`povl.closed_loop.recency`), as plain arrays."""
    s = trace.scenario
    return {
        "forecaster": trace.forecaster, "recording_id": s.recording_id, "track_id": s.track_id,
        "start_step": s.start_step, "start_offset": s.start_offset, "road": s.road_key, "ramp": s.ramp,
        "clearance_m": trace.clearance, "ittc": trace.ittc, "jerk": trace.jerk,
        "force_kN": np.abs(trace.controls[:, 0]) / 1000.0, "steer_rad": trace.controls[:, 1],
        "solved": trace.solved, "failsafe": trace.failsafe, "slack_m": trace.slack,
        "solve_ms": trace.solve_time_s * 1000.0, "plan_ms": trace.plan_time_s * 1000.0,
        "step_ms": trace.step_time_s * 1000.0, "contingency": trace.contingency,
        "collision": trace.collision, "at_fault": trace.at_fault, "off_road": trace.off_road,
        "merged": trace.merged, "merge_step": trace.merge_step, "recorded_merged": trace.recorded_merged,
        "density": trace.density, "ttc_s": trace.ttc, "plan_distance_m": trace.plan_distance,
        "commit_step": trace.commit_step, "recently_observed": recently_observed, "lag_gap_s": trace.lag_gap_s,
        "recorded_merge_step": s.recorded_merge_step, "accel": np.diff(trace.states[:, 1]) / dt,
        "distance_m": float(trace.states[-1, 0] - trace.states[0, 0]), "dt": dt, "ttc_horizon_s": ttc_horizon_s,
        "speed": trace.states[1:, 1], "committed": trace.committed, "gap_checked": trace.gap_checked,
        "accepted": trace.accepted, "oracle_known": trace.oracle_known, "oracle_accepted": trace.oracle_accepted,
        "conflict_ttc_s": trace.conflict_ttc, "plan_distance_max_m": trace.plan_distance_max,
        "lag_decel_max": trace.lag_decel_max, "lag_drac_max": trace.lag_drac_max, "merge_pet_s": trace.merge_pet_s,
        "executed_cost": trace.executed_cost,
    }


def step_table(results: list[dict[str, Any]]) -> pd.DataFrame:
    """One row per closed-loop step of every trace."""
    frames = []
    for r in results:
        k = len(r["ittc"])
        frames.append(pd.DataFrame({
            "forecaster": r["forecaster"], "recording_id": r["recording_id"], "track_id": r["track_id"],
            "start_offset": r["start_offset"], "k": np.arange(k), "clearance_m": r["clearance_m"],
            "ittc": r["ittc"], "jerk": r["jerk"], "force_kN": r["force_kN"],
            "steer_rad": r["steer_rad"], "solved": r["solved"], "failsafe": r["failsafe"],
            "slack_leader_m": r["slack_m"][:, 0], "slack_lag_m": r["slack_m"][:, 1], "slack_road_m": r["slack_m"][:, 2],
            "solve_ms": r["solve_ms"], "plan_ms": r["plan_ms"],
            # results stored before the whole step was timed have none
            "step_ms": r.get("step_ms", np.full(k, np.nan)),
            "contingency": r.get("contingency", np.zeros(k, bool)),  # a contingency plan this step
            "collision": r["collision"],
            "at_fault": r["at_fault"], "off_road": r["off_road"], "ttc_s": r["ttc_s"],
            "plan_distance_m": r["plan_distance_m"], "plan_distance_max_m": r["plan_distance_max_m"],
        }))
    return pd.concat(frames, ignore_index=True)


def scenario_table(results: list[dict[str, Any]]) -> pd.DataFrame:
    """One row per trace: its outcome (a collision's fault is that of its first contact)."""
    rows = []
    for r in results:
        collision = np.asarray(r["collision"], bool)
        first_at_fault = bool(collision.any()) and bool(np.asarray(r["at_fault"])[np.argmax(collision)])
        rows.append({
            "forecaster": r["forecaster"], "recording_id": r["recording_id"], "track_id": r["track_id"],
            "road": r["road"], "ramp": r["ramp"],
            "start_step": r["start_step"], "start_offset": r["start_offset"], "steps": len(r["ittc"]),
            "merged": r["merged"], "merge_step": r["merge_step"], "recorded_merged": r["recorded_merged"],
            "density_veh_km": r["density"], "density_stratum": density_stratum(r["density"]),
            "collided": bool(collision.any()), "at_fault": first_at_fault,
            "off_road": bool(np.any(r["off_road"])),
            "failures": int(np.sum(~np.asarray(r["solved"], bool))),
            "failsafe_steps": int(np.sum(r["failsafe"])),
            "slack_steps": int(np.sum(np.asarray(r["slack_m"]).max(axis=1, initial=0.0) > SLACK_USED_M)),
            "min_clearance_m": float(np.min(r["clearance_m"])) if len(r["clearance_m"]) else np.inf,
            **_closed_loop_metrics(r),
        })
    return pd.DataFrame(rows)


def _closed_loop_metrics(r: dict[str, Any]) -> dict[str, Any]:
    """The nuPlan-like per-scenario metrics of one result (:mod:`povl.study.comparisons`)."""
    ttc = np.asarray(r["ttc_s"], np.float64)
    accel, jerk = np.asarray(r["accel"], np.float64), np.asarray(r["jerk"], np.float64)
    cap = float(r["ttc_horizon_s"])  # "no contact within the look-ahead" counts as the look-ahead
    min_ttc = float(np.minimum(ttc, cap).min()) if len(ttc) else cap
    merge_step = int(r["merge_step"])
    comfortable = bool(((accel >= COMFORT_ACCEL[0]) & (accel <= COMFORT_ACCEL[1])).all()
                       and (np.nan_to_num(jerk) <= COMFORT_JERK).all())
    return {
        "min_ttc_s": min_ttc, "ttc_within_bound": min_ttc >= TTC_BOUND_S,
        "mean_jerk": float(np.nanmean(jerk)) if np.isfinite(jerk).any() else np.nan,
        "comfortable": comfortable, "drivable": not bool(np.any(r["off_road"])),
        "merge_time_s": (merge_step + 1) * float(r["dt"]) if merge_step >= 0 else np.nan,
        "distance_m": float(r["distance_m"]), "commit_step": int(r["commit_step"]),
        "recently_observed": bool(r["recently_observed"]), "lag_gap_s": float(r["lag_gap_s"]),
        "lag_stratum": lag_stratum(float(r["lag_gap_s"])), "recorded_merge_step": int(r["recorded_merge_step"]),
        # the lag vehicle's side of the merge (results stored before it was measured have none)
        **{name: float(r.get(name, np.nan)) for name in ("lag_decel_max", "lag_drac_max", "merge_pet_s",
                                                         "executed_cost")},
        "contingency_steps": int(np.sum(r.get("contingency", []))),
        "lag_drac_conflict": float(r.get("lag_drac_max", np.nan) > DRAC_CONFLICT)
        if np.isfinite(r.get("lag_drac_max", np.nan)) else np.nan,
        **_decision_metrics(r),
    }


def _decision_metrics(r: dict[str, Any]) -> dict[str, Any]:
    """The per-scenario measures that respond to the forecast: the gap decisions against the oracle
    given the true futures (:mod:`povl.closed_loop.decisions`), aborted lane changes, time standing,
    and the time-exposed and time-integrated TTC (Minderhoud and Bovy 2001) to the vehicles ahead and
    in the target lane."""
    dt = float(r["dt"])
    known = np.asarray(r["oracle_known"], bool)
    accepted, oracle = np.asarray(r["accepted"], bool), np.asarray(r["oracle_accepted"], bool)
    unsafe, lost = int((known & accepted & ~oracle).sum()), int((known & ~accepted & oracle).sum())
    committed = np.asarray(r["committed"], bool)
    ttc = np.asarray(r["conflict_ttc_s"], np.float64)
    short = np.clip(TET_TTC_S - ttc, 0.0, None)  # inf (no conflict) gives 0
    return {
        "gap_checks": int(known.sum()), "unsafe_accepts": unsafe, "lost_chances": lost,
        "decision_error_rate": (unsafe + lost) / int(known.sum()) if known.any() else np.nan,
        "aborts": int((committed[:-1] & ~committed[1:]).sum()),
        "standing_s": dt * int((np.asarray(r["speed"], np.float64) < STANDING_SPEED).sum()),
        "tet_s": dt * int((ttc < TET_TTC_S).sum()), "tit_s2": dt * float(short.sum()),
    }


def density_stratum(density: float) -> str:
    """The density stratum label of main lane 1's vehicles per km."""
    low, high = DENSITY_BINS
    return f"< {low:g}/km" if density < low else f"{low:g}–{high:g}/km" if density < high else f"≥ {high:g}/km"


def merge_table(outcomes: pd.DataFrame, names: Sequence[str]) -> list[dict[str, Any]]:
    """Per density stratum: scenarios, the recorded drivers' merges and each forecaster's within the same steps."""
    rows = []
    low, high = DENSITY_BINS
    for label in (density_stratum(0.0), density_stratum(low), density_stratum(high)):
        part = outcomes[outcomes["density_stratum"] == label]
        first = part[part["forecaster"] == names[0]] if len(names) else part
        row: dict[str, Any] = {"stratum": label, "scenarios": len(first),
                               "recorded_merged": int(first["recorded_merged"].sum())}
        for name in names:
            row[f"merged_{name}"] = int(part.loc[part["forecaster"] == name, "merged"].sum())
        rows.append(row)
    return rows


def table_ii(steps: pd.DataFrame, names: Sequence[str], paper_protocol: bool = False) -> list[dict[str, Any]]:
    """The paper's Table II: per distance bin, iTTC, mean |jerk| and mean |F_u| per forecaster.

    A step is in bin ``< D`` when the nearest vehicle within 50 m of the EV is within ``D`` [m] of the
    EV's planned trajectory at that step (its 5-s plan, as a polyline); row ``"all"`` takes every
    step. iTTC is the inverse of the average time to collision over the bin's steps that have one
    (:meth:`ClosedLoop._ttc`: boxes at constant velocity within 5 s), 0 without any. ``improvement_%``
    is ``(CV - POVL) / CV`` (positive: POVL lower).

    With ``paper_protocol`` the table as the paper defines it, in our reading: a step is in bin ``< D``
    when **every** vehicle within 50 m (the farthest of them) is within ``D`` of the planned trajectory,
    and iTTC is the mean over the bin's steps of the step's largest centre-distance iTTC (closing
    speed over distance, 0 when not closing; :func:`~povl.closed_loop.safety_measures.inverse_ttc`),
    which can fall below 0.2 1/s as the paper's values do, where the inverse of a mean 5-s-capped
    TTC cannot.
    """
    rows = []
    column = "plan_distance_max_m" if paper_protocol else "plan_distance_m"
    for bound in (*DISTANCE_BINS_M, np.inf):
        inside = steps[steps[column] < bound] if np.isfinite(bound) else steps
        row: dict[str, Any] = {"plan_distance_below_m": "all" if np.isinf(bound) else bound}
        finite = inside[np.isfinite(inside["ttc_s"])]
        mean_ttc = finite.groupby("forecaster")["ttc_s"].mean()
        mean_centre_ittc = inside.groupby("forecaster")["ittc"].mean()
        counts = inside.groupby("forecaster")["ttc_s"].count()
        for name in names:
            ttc = float(mean_ttc.get(name, np.nan))
            if paper_protocol:
                row[f"ittc_{name}"] = float(mean_centre_ittc.get(name, np.nan))
            else:
                row[f"ittc_{name}"] = 1.0 / ttc if np.isfinite(ttc) and ttc > 0 else 0.0
            row[f"steps_{name}"] = int(counts.get(name, 0))
            row[f"steps_with_ttc_{name}"] = int((finite["forecaster"] == name).sum())
        for key in ("jerk", "force_kN"):
            means = inside.groupby("forecaster")[key].mean()
            for name in names:
                row[f"{key}_{name}"] = float(means.get(name, np.nan))
        for key, _ in METRICS:
            cv, povl = row.get(f"{key}_CV", np.nan), row.get(f"{key}_POVL", np.nan)
            row[f"{key}_improvement_%"] = float(100.0 * (cv - povl) / cv) if cv and np.isfinite(povl) else np.nan
        rows.append(row)
    return rows


def summary_table(steps: pd.DataFrame, outcomes: pd.DataFrame, names: Sequence[str]) -> list[dict[str, Any]]:
    """Per forecaster: merges, collisions by fault, road departures, fail-safe and slack use, solver
    failures and the solve and whole ``plan()`` times."""
    rows = []
    for name in names:
        s, o = steps[steps["forecaster"] == name], outcomes[outcomes["forecaster"] == name]
        slack = s[["slack_leader_m", "slack_lag_m", "slack_road_m"]].to_numpy().max(axis=1, initial=0.0)
        rows.append({
            "forecaster": name, "scenarios": len(o), "steps": len(s),
            "merged": int(o["merged"].sum()), "recorded_merged": int(o["recorded_merged"].sum()),
            "collisions": int(o["collided"].sum()), "at_fault": int(o["at_fault"].sum()),
            "not_at_fault": int((o["collided"] & ~o["at_fault"]).sum()),
            "off_road": int(o["off_road"].sum()), "failsafe_steps": int(s["failsafe"].astype(bool).sum()),
            "slack_steps": int((slack > SLACK_USED_M).sum()),
            "solver_failures": int((~s["solved"].astype(bool)).sum()),
            "solve_median_ms": float(s["solve_ms"].median()), "solve_p95_ms": float(s["solve_ms"].quantile(0.95)),
            "plan_median_ms": float(s["plan_ms"].median()), "plan_p95_ms": float(s["plan_ms"].quantile(0.95)),
            "min_clearance_m": float(o["min_clearance_m"].min()),
        })
    return rows
