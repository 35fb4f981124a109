"""The closed-loop study's comparisons: nuPlan-like outcomes, paired bootstrap differences, strata,
and the study's own sensitivity check.

Each scenario is run once per forecaster on the same world, so forecasters are compared **paired**:
per scenario the difference of a metric between two forecasters, averaged over the scenarios,
with a 95 % interval from resampling scenarios (``BOOTSTRAP_DRAWS`` draws, seeded).

Per-scenario metrics (one row of ``scenarios.csv``):
- ``at_fault``: the EV's first contact was its fault (:func:`povl.closed_loop.collisions.at_fault`);
- ``min_ttc_s``: the smallest time to collision over the run (boxes at constant velocity, vehicles
  within 50 m; capped at the 5-s look-ahead, so "never on a collision course" counts as 5 s);
- ``ttc_within_bound``: ``min_ttc_s`` >= 0.95 s (nuPlan's bound);
- ``mean_jerk``: mean |longitudinal jerk| [m/s^3]; ``comfortable``: acceleration within
  [-4.05, 2.40] m/s^2 and |jerk| <= 4.13 m/s^3 at every step (nuPlan's limits);
- ``drivable``: the EV's centre never left the road; progress: ``merged``, ``merge_time_s`` and
  ``distance_m``;
- what responds to the forecast: ``unsafe_accepts`` and ``lost_chances`` (steps at which the gap
  decision differs from an oracle's given the true futures on the same state), their
  ``decision_error_rate`` per judged gap check, ``aborts``, ``standing_s`` (speed below 0.5 m/s),
  ``tet_s`` and ``tit_s2``: the time-exposed and time-integrated TTC (TTC* = 3 s) to the vehicles
  ahead of the EV and in the target lane;
- the lag vehicle's side of a merge: its largest deceleration and DRAC, and ``lag_drac_conflict``,
  whether that DRAC exceeded ``DRAC_CONFLICT`` (a near-zero gap makes a DRAC of thousands of m/s²,
  so its mean over scenarios is set by a few of them; the share above the threshold is not).

The paired intervals resample vehicles, not scenarios: a vehicle's start offsets are one cluster
(they share its traffic).
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise
from typing import Any

import numpy as np
import pandas as pd

BOOTSTRAP_DRAWS = 2000
TTC_BOUND_S = 0.95  # nuPlan's time-to-collision bound
COMFORT_ACCEL = (-4.05, 2.40)  # [m/s^2] nuPlan's longitudinal acceleration limits
COMFORT_JERK = 4.13  # [m/s^3] nuPlan's longitudinal jerk limit
TET_TTC_S = 3.0  # [s] TTC* of the time-exposed and time-integrated TTC (Minderhoud and Bovy 2001)
STANDING_SPEED = 0.5  # [m/s] below which the EV stands
DRAC_CONFLICT = 3.4  # [m/s^2] a DRAC above it marks a critical merge (the criticality-metrics catalogue: Huber 2020)
PAIRED_METRICS = (("decision_error_rate", "gap decision error rate"), ("unsafe_accepts", "unsafe accepts"),
                  ("lost_chances", "lost chances"), ("merged", "merge success"),
                  ("merge_time_s", "time to merge [s] (both merged)"), ("tet_s", "TET [s]"),
                  ("tit_s2", "TIT [s²]"), ("standing_s", "time standing [s]"),
                  ("at_fault", "at-fault collision rate"), ("min_ttc_s", "min TTC [s]"),
                  ("mean_jerk", "mean |jerk| [m/s³]"),
                  ("lag_decel_max", "lag vehicle's largest deceleration [m/s²] (both merged)"),
                  ("lag_drac_max", "lag vehicle's largest DRAC [m/s²] (both merged)"),
                  ("lag_drac_conflict", "lag vehicle's DRAC above 3.4 m/s² (both merged)"),
                  ("merge_pet_s", "PET at the merge [s] (both merged)"),
                  ("executed_cost", "executed cost per step (paper objective; the regret's difference)"))
LAG_GAP_BINS_S = (1.0, 2.0)
SENSITIVITY_METRICS = ("decision_error_rate", "at_fault", "min_ttc_s")
SELF_CHECK_METRICS = ("decision_error_rate", "merge_time_s", "merged", "tet_s", "at_fault")
SELF_CHECK_RANKED_BY = ("decision_error_rate", "merge_time_s")  # must rise from each forecast to the worse one


def lag_stratum(gap_s: float) -> str:
    """The lag vehicle's time-gap stratum at the start."""
    low, high = LAG_GAP_BINS_S
    if not np.isfinite(gap_s):
        return "no lag vehicle"
    return f"< {low:g} s" if gap_s < low else f"{low:g}–{high:g} s" if gap_s < high else f"≥ {high:g} s"


def scenario_key(outcomes: pd.DataFrame) -> pd.Series:
    """One key per scenario (recording, road, track, start step)."""
    return (outcomes["recording_id"].astype(str) + "/" + outcomes["road"].astype(str) + "/"
            + outcomes["track_id"].astype(str) + "/" + outcomes["start_step"].astype(str))


def vehicle_key(outcomes: pd.DataFrame) -> pd.Series:
    """One key per replaced vehicle (recording, road, track): the bootstrap's cluster."""
    return (outcomes["recording_id"].astype(str) + "/" + outcomes["road"].astype(str) + "/"
            + outcomes["track_id"].astype(str))


def paired(outcomes: pd.DataFrame, metric: str, first: str, second: str, scenarios: pd.Index | None = None,
           seed: int = 0) -> dict[str, Any]:
    """Mean per-scenario difference ``first - second`` of ``metric`` (scenarios where both have a value)
    with a 95 % interval from a bootstrap that resamples vehicles."""
    keyed = outcomes.assign(key=scenario_key(outcomes), vehicle=vehicle_key(outcomes))
    table = keyed.pivot_table(index=["key", "vehicle"], columns="forecaster", values=metric, aggfunc="first")
    if first not in table or second not in table:
        return {"scenarios": 0, "vehicles": 0, "mean": np.nan, "ci95": [np.nan, np.nan]}
    if scenarios is not None:
        table = table[table.index.get_level_values("key").isin(scenarios)]
    diff = (table[first].astype(float) - table[second].astype(float)).dropna()
    if len(diff) == 0:
        return {"scenarios": 0, "vehicles": 0, "mean": np.nan, "ci95": [np.nan, np.nan]}
    lo, hi = clustered_interval(diff.to_numpy(), diff.index.get_level_values("vehicle").to_numpy(), seed)
    both = table.loc[diff.index]
    return {"scenarios": len(diff), "vehicles": int(diff.index.get_level_values("vehicle").nunique()),
            "mean": float(diff.mean()), "ci95": [lo, hi],
            f"mean_{first}": float(both[first].astype(float).mean()),
            f"mean_{second}": float(both[second].astype(float).mean())}


def clustered_interval(values: np.ndarray, clusters: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """95 % bootstrap interval of the mean of ``values`` ``(N,)``, resampling whole ``clusters`` ``(N,)``
    with replacement (``BOOTSTRAP_DRAWS`` draws, seeded)."""
    _, index = np.unique(clusters, return_inverse=True)
    sums = np.bincount(index, weights=values)
    counts = np.bincount(index).astype(np.float64)
    rng = np.random.default_rng([seed, 23])
    draws = rng.integers(0, len(sums), (BOOTSTRAP_DRAWS, len(sums)))
    means = sums[draws].sum(axis=1) / counts[draws].sum(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def strata(outcomes: pd.DataFrame, first: str, second: str) -> dict[str, pd.Index]:
    """The scenario keys of every stratum: all, recently observed (from perception alone,
    :mod:`povl.closed_loop.recency`), not recently observed, main lane 1's density, the lag vehicle's
    time gap."""
    keyed = outcomes.assign(key=scenario_key(outcomes))
    pair = keyed[keyed["forecaster"].isin([first, second])]
    recent = pd.Index(pair.loc[pair["recently_observed"].astype(bool), "key"].unique())
    every = pd.Index(keyed["key"].unique())
    out = {"all": every, "recently observed": recent, "not recently observed": every.difference(recent)}
    base = keyed.drop_duplicates("key")
    for column, label in (("density_stratum", "density"), ("lag_stratum", "lag gap")):
        for value in sorted(base[column].unique()):
            out[f"{label} {value}"] = pd.Index(base.loc[base[column] == value, "key"])
    return out


def paired_table(outcomes: pd.DataFrame, first: str = "CV", second: str = "POVL", seed: int = 0
                 ) -> list[dict[str, Any]]:
    """Per stratum and metric: the paired difference ``first - second`` with its interval."""
    rows = []
    for name, keys in strata(outcomes, first, second).items():
        for metric, label in PAIRED_METRICS:
            result = paired(outcomes, metric, first, second, keys, seed)
            rows.append({"stratum": name, "metric": label, "difference": f"{first} − {second}", **result})
    return rows


def wilson_interval(events: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval (95 % for ``z`` = 1.96) of a proportion of ``events`` in ``trials``; it stays
    informative at 0 events, where a bootstrap interval collapses to [0, 0]."""
    if trials <= 0:
        return (float("nan"), float("nan"))
    p = events / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * np.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return (max(0.0, float(centre - half)), min(1.0, float(centre + half)))


def outcome_table(outcomes: pd.DataFrame, steps: pd.DataFrame, names: Sequence[str]) -> list[dict[str, Any]]:
    """nuPlan-like closed-loop metrics per forecaster (the at-fault rate with its Wilson 95 % interval [%])."""
    rows = []
    for name in names:
        o, s = outcomes[outcomes["forecaster"] == name], steps[steps["forecaster"] == name]
        merged = o[o["merged"].astype(bool)]
        rows.append({
            "forecaster": name, "scenarios": len(o), "steps": len(s),
            "at_fault": int(o["at_fault"].sum()),
            "at_fault_%_95ci": "[" + ", ".join(f"{100 * v:.1f}" for v in wilson_interval(int(o["at_fault"].sum()),
                                                                                       len(o))) + "]",
            "collisions": int(o["collided"].sum()),
            "ttc_within_bound_%": 100.0 * float(o["ttc_within_bound"].mean()),
            "min_ttc_median_s": float(o["min_ttc_s"].median()),
            "drivable_%": 100.0 * float(o["drivable"].mean()),
            "merged_%": 100.0 * float(o["merged"].mean()),
            "merge_time_median_s": float(merged["merge_time_s"].median()) if len(merged) else np.nan,
            "distance_mean_m": float(o["distance_m"].mean()),
            "comfortable_%": 100.0 * float(o["comfortable"].mean()),
            "mean_jerk": float(o["mean_jerk"].mean()),
            "failsafe_steps": int(s["failsafe"].astype(bool).sum()),
            "solver_failures": int((~s["solved"].astype(bool)).sum()),
            "plan_median_ms": float(s["plan_ms"].median()), "plan_p95_ms": float(s["plan_ms"].quantile(0.95)),
            **_decision_summary(o),
        })
    return rows


def _decision_summary(o: pd.DataFrame) -> dict[str, Any]:
    """One forecaster's gap decisions against the oracle, pooled over its scenarios, and the means of
    the aborts, time standing, TET and TIT."""
    checks = int(o["gap_checks"].sum()) if "gap_checks" in o else 0
    if not checks:
        return {"gap_checks": 0}
    unsafe, lost = int(o["unsafe_accepts"].sum()), int(o["lost_chances"].sum())
    return {"gap_checks": checks, "unsafe_accepts": unsafe, "lost_chances": lost,
            "decision_error_%": 100.0 * (unsafe + lost) / checks, "aborts": int(o["aborts"].sum()),
            "standing_mean_s": float(o["standing_s"].mean()), "tet_mean_s": float(o["tet_s"].mean()),
            "tit_mean_s2": float(o["tit_s2"].mean())}


def sensitivity_table(outcomes: pd.DataFrame, order: Sequence[str], seed: int = 0) -> dict[str, Any]:
    """Whether the study ranks forecasters of known quality in order (GT, noisier GT, CV).

    Per forecaster the gap decision error rate, the at-fault rate and the mean min TTC with bootstrap
    intervals over vehicles, and the paired difference of each to the next one in ``order``;
    ``ranked`` says whether every step of the order is no better than the previous (decision error
    and at-fault rate up or equal, min TTC down or equal).
    """
    present, rows, steps = _ordered_comparison(outcomes, order, [m for m in SENSITIVITY_METRICS if m in outcomes],
                                               seed)
    ranked = all(s["at_fault"]["mean"] >= 0 and s["min_ttc_s"]["mean"] <= 0
                 and not (s.get("decision_error_rate", {}).get("mean", 0.0) < 0) for s in steps)
    return {"order": present, "rows": rows, "steps": steps, "ranked": bool(ranked)}


def self_check_table(outcomes: pd.DataFrame, order: Sequence[str], seed: int = 0) -> dict[str, Any]:
    """Whether the study ranks forecasts of known quality in ``order`` (GT, GT displaced as POVL errs,
    GT displaced as CV errs: :mod:`povl.closed_loop.matched_noise`).

    Per forecaster the means of :data:`SELF_CHECK_METRICS` with 95 % intervals (bootstrap over
    vehicles), and per neighbouring pair the paired difference worse − better. ``ranked``: every
    difference of :data:`SELF_CHECK_RANKED_BY` is positive; ``separated``: every one of their
    intervals lies above 0 (the study resolves the difference). Only a study that passes is fit to
    compare the real forecasters.
    """
    present, rows, steps = _ordered_comparison(outcomes, order, SELF_CHECK_METRICS, seed)
    ranked = bool(steps) and all(s[m]["mean"] > 0 for s in steps for m in SELF_CHECK_RANKED_BY)
    separated = bool(steps) and all(s[m]["ci95"][0] > 0 for s in steps for m in SELF_CHECK_RANKED_BY)
    return {"order": present, "ranked_by": list(SELF_CHECK_RANKED_BY), "rows": rows, "steps": steps,
            "ranked": ranked, "separated": separated}


def _ordered_comparison(outcomes: pd.DataFrame, order: Sequence[str], metrics: Sequence[str], seed: int
                        ) -> tuple[list[str], list[dict[str, Any]], list[dict[str, Any]]]:
    """The forecasters of ``order`` present in ``outcomes``; per forecaster the mean of each of ``metrics``
    over its scenarios where it is finite, with a 95 % interval from a bootstrap over vehicles; per
    neighbouring pair the paired difference worse − better of each."""
    present = [n for n in order if n in set(outcomes["forecaster"])]
    rows = []
    for name in present:
        o = outcomes[outcomes["forecaster"] == name]
        row: dict[str, Any] = {"forecaster": name, "scenarios": len(o)}
        for metric in metrics:
            valid = o[np.isfinite(o[metric].astype(float))]
            values = valid[metric].astype(float).to_numpy()
            row[metric] = float(values.mean()) if len(values) else np.nan
            row[f"{metric}_ci95"] = (list(clustered_interval(values, vehicle_key(valid).to_numpy(), seed))
                                     if len(values) else [np.nan, np.nan])
        rows.append(row)
    steps = [{"pair": f"{worse} − {better}", **{m: paired(outcomes, m, worse, better, seed=seed) for m in metrics}}
             for better, worse in pairwise(present)]
    return present, rows, steps
