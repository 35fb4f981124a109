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
  ``distance_m``.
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
PAIRED_METRICS = (("at_fault", "at-fault collision rate"), ("min_ttc_s", "min TTC [s]"),
                  ("mean_jerk", "mean |jerk| [m/s³]"))
LAG_GAP_BINS_S = (1.0, 2.0)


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


def paired(outcomes: pd.DataFrame, metric: str, first: str, second: str, scenarios: pd.Index | None = None,
           seed: int = 0) -> dict[str, Any]:
    """Mean per-scenario difference ``first - second`` of ``metric`` with a bootstrap 95 % interval."""
    table = outcomes.assign(key=scenario_key(outcomes)).pivot_table(index="key", columns="forecaster",
                                                                     values=metric, aggfunc="first")
    if first not in table or second not in table:
        return {"scenarios": 0, "mean": np.nan, "ci95": [np.nan, np.nan]}
    if scenarios is not None:
        table = table[table.index.isin(scenarios)]
    diff = (table[first].astype(float) - table[second].astype(float)).dropna().to_numpy()
    if len(diff) == 0:
        return {"scenarios": 0, "mean": np.nan, "ci95": [np.nan, np.nan]}
    rng = np.random.default_rng([seed, 23])
    draws = diff[rng.integers(0, len(diff), (BOOTSTRAP_DRAWS, len(diff)))].mean(axis=1)
    lo, hi = np.percentile(draws, [2.5, 97.5])
    return {"scenarios": len(diff), "mean": float(diff.mean()), "ci95": [float(lo), float(hi)],
            f"mean_{first}": float(table[first].astype(float).mean()),
            f"mean_{second}": float(table[second].astype(float).mean())}


def strata(outcomes: pd.DataFrame, first: str, second: str) -> dict[str, pd.Index]:
    """The scenario keys of every stratum: all, recently observed (in either forecaster's run), not
    recently observed, main lane 1's density, the lag vehicle's time gap."""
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
        })
    return rows


def sensitivity_table(outcomes: pd.DataFrame, order: Sequence[str], seed: int = 0) -> dict[str, Any]:
    """Whether the study ranks forecasters of known quality in order (GT, noisier GT, CV).

    Per forecaster the at-fault rate and the mean min TTC with bootstrap intervals over scenarios,
    and the paired difference of each to the next one in ``order``; ``ranked`` says whether every
    step of the order is no better than the previous (at-fault rate up or equal, min TTC down or equal).
    """
    present = [n for n in order if n in set(outcomes["forecaster"])]
    rows = []
    for name in present:
        o = outcomes[outcomes["forecaster"] == name]
        row: dict[str, Any] = {"forecaster": name, "scenarios": len(o)}
        for metric in ("at_fault", "min_ttc_s"):
            values = o[metric].astype(float).to_numpy()
            rng = np.random.default_rng([seed, 29])
            draws = values[rng.integers(0, len(values), (BOOTSTRAP_DRAWS, len(values)))].mean(axis=1)
            row[metric] = float(values.mean())
            row[f"{metric}_ci95"] = [float(v) for v in np.percentile(draws, [2.5, 97.5])]
        rows.append(row)
    steps = []
    for better, worse in pairwise(present):
        steps.append({"pair": f"{worse} − {better}",
                      "at_fault": paired(outcomes, "at_fault", worse, better, seed=seed),
                      "min_ttc_s": paired(outcomes, "min_ttc_s", worse, better, seed=seed)})
    ranked = all(s["at_fault"]["mean"] >= 0 and s["min_ttc_s"]["mean"] <= 0 for s in steps)
    return {"order": present, "rows": rows, "steps": steps, "ranked": bool(ranked)}
