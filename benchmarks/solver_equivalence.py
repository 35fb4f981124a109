"""Is one planner solver equivalent to another on a planning study's scenarios? (prints JSON)

Reads two ``povl plan`` output folders that ran the same scenarios with different ``--solver``
(e.g. ``ipopt`` and ``rti``) and compares, per forecaster they share, scenario by scenario: merge
success (paired difference, 95 % bootstrap interval over scenarios), the median time to merge and
the median paired difference where both merged, at-fault contacts, fail-safe steps, and the whole
``plan()`` call's and the EV's whole step's median / p95 times. The candidate is *equivalent* when
the merge-success interval lies within +-2 points, the median time to merge moves by at most 0.2 s
and it has no more at-fault contacts.

Usage: python benchmarks/solver_equivalence.py REFERENCE_STUDY CANDIDATE_STUDY
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from machine import machine

MERGE_MARGIN = 0.02  # merge success, either way
TIME_MARGIN_S = 0.2  # median time to merge, either way
BOOTSTRAP = 2000


def results(study: Path) -> dict[tuple, dict]:
    """Every stored result of a study folder by (recording, track, start step, forecaster)."""
    out = {}
    for path in sorted((study / "scenarios").glob("*.json")):
        for row in json.loads(path.read_text(encoding="utf-8"))["results"]:
            out[row["recording_id"], row["track_id"], row["start_step"], row["forecaster"]] = row
    return out


def merge_time(row: dict) -> float:
    """[s] from the scenario's start to the merge (NaN without one)."""
    return row["merge_step"] * row["dt"] if row["merged"] else float("nan")


def compare(reference: list[dict], candidate: list[dict], rng: np.random.Generator) -> dict:
    """The paired comparison of one forecaster's results (same scenarios, same order)."""
    merged_ref = np.array([r["merged"] for r in reference], float)
    merged_new = np.array([r["merged"] for r in candidate], float)
    diff = merged_new - merged_ref
    draws = rng.integers(0, len(diff), (BOOTSTRAP, len(diff)))
    low, high = np.percentile(diff[draws].mean(axis=1), [2.5, 97.5])
    t_ref = np.array([merge_time(r) for r in reference])
    t_new = np.array([merge_time(r) for r in candidate])
    both = np.isfinite(t_ref) & np.isfinite(t_new)
    median_shift = float(np.nanmedian(t_new) - np.nanmedian(t_ref))
    faults = [sum(any(r["at_fault"]) for r in rows) for rows in (reference, candidate)]

    def times(rows: list[dict], key: str) -> dict | None:
        if any(key not in r for r in rows):  # results stored before the whole step was timed
            return None
        ms = np.concatenate([r[key] for r in rows])
        return {"median": round(float(np.median(ms)), 2), "p95": round(float(np.percentile(ms, 95)), 2)}

    return {
        "scenarios": len(diff),
        "merge_success": [round(float(merged_ref.mean()), 4), round(float(merged_new.mean()), 4)],
        "merge_success_difference": round(float(diff.mean()), 4),
        "merge_success_difference_95": [round(float(low), 4), round(float(high), 4)],
        "same_outcome": round(float((diff == 0).mean()), 4),
        "median_time_to_merge_s": [round(float(np.nanmedian(t_ref)), 2), round(float(np.nanmedian(t_new)), 2)],
        "median_time_to_merge_shift_s": round(median_shift, 2),
        "paired_time_difference_median_s": (round(float(np.median(t_new[both] - t_ref[both])), 2)
                                            if both.any() else None),
        "at_fault_contacts": faults,
        "failsafe_steps": [int(sum(sum(r["failsafe"]) for r in rows)) for rows in (reference, candidate)],
        "plan_ms": [times(rows, "plan_ms") for rows in (reference, candidate)],
        "step_ms": [times(rows, "step_ms") for rows in (reference, candidate)],
        "equivalent": bool(-MERGE_MARGIN <= low and high <= MERGE_MARGIN and abs(median_shift) <= TIME_MARGIN_S
                           and faults[1] <= faults[0]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("reference", type=Path, help="The study planned with the reference solver.")
    parser.add_argument("candidate", type=Path, help="The same scenarios planned with the candidate solver.")
    args = parser.parse_args()
    reference, candidate = results(args.reference), results(args.candidate)
    shared = sorted(set(reference) & set(candidate))
    if not shared:
        raise SystemExit("the two studies share no scenario and forecaster")
    solvers = [json.loads((study / "study.json").read_text(encoding="utf-8"))["params"]["mpc"]["solver"]
               for study in (args.reference, args.candidate)]
    rng = np.random.default_rng(0)
    by_forecaster = {}
    for name in sorted({key[3] for key in shared}):
        keys = [key for key in shared if key[3] == name]
        by_forecaster[name] = compare([reference[k] for k in keys], [candidate[k] for k in keys], rng)
    print(json.dumps({"benchmark": "solver_equivalence", **machine(), "solvers": solvers,
                      "margins": {"merge_success": MERGE_MARGIN, "median_time_to_merge_s": TIME_MARGIN_S},
                      "forecasters": by_forecaster,
                      "equivalent": all(v["equivalent"] for v in by_forecaster.values())}, indent=2))


if __name__ == "__main__":
    main()
