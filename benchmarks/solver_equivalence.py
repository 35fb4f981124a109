"""Is one planner solver equivalent to another on a planning study's scenarios? (prints JSON)

Reads two ``povl plan`` output folders that ran the same scenarios with different ``--solver``
(e.g. ``ipopt`` and ``rti``) and compares, per forecaster they share, scenario by scenario: merge
success and time to merge where both merged (paired differences with the study's 95 % bootstrap
interval over vehicles), the median time to merge, at-fault contacts, fail-safe steps, and the whole
``plan()`` call's and the EV's whole step's median / p95 times. The candidate is *equivalent* when
the merge-success interval lies within +-2 points, the median time to merge moves by at most 0.2 s
and it has no more at-fault contacts.

Usage: python benchmarks/solver_equivalence.py REFERENCE_STUDY CANDIDATE_STUDY
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd

from machine import machine
from povl.study.comparisons import paired

MERGE_MARGIN = 0.02  # merge success, either way
TIME_MARGIN_S = 0.2  # median time to merge, either way


def tables(study: Path, tag: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    """A study folder's per-scenario outcomes and per-step rows (``povl plan``'s ``scenarios.csv`` and
    ``steps.csv``), each forecaster renamed ``<name>@<tag>`` so that two studies pair like forecasters."""
    out = []
    for name in ("scenarios.csv", "steps.csv"):
        table = pd.read_csv(study / name)
        out.append(table.assign(forecaster=table["forecaster"] + "@" + tag))
    return out[0], out[1]


def times(steps: pd.DataFrame, key: str) -> dict | None:
    """Median and p95 of a per-step time [ms] (``None`` for results stored before it was timed)."""
    if key not in steps or steps[key].isna().all():
        return None
    return {"median": round(float(steps[key].median()), 2), "p95": round(float(steps[key].quantile(0.95)), 2)}


def compare(outcomes: pd.DataFrame, steps: pd.DataFrame, name: str) -> dict:
    """Forecaster ``name`` under the candidate solver against the reference, paired per scenario
    (the study's own paired bootstrap over vehicles, :func:`povl.study.comparisons.paired`)."""
    ref, new = f"{name}@reference", f"{name}@candidate"
    merged = paired(outcomes, "merged", new, ref)
    timed = paired(outcomes, "merge_time_s", new, ref)
    rows = {tag: outcomes[outcomes["forecaster"] == f"{name}@{tag}"] for tag in ("reference", "candidate")}
    medians = [float(rows[tag]["merge_time_s"].median()) for tag in ("reference", "candidate")]
    faults = [int(rows[tag]["at_fault"].astype(bool).sum()) for tag in ("reference", "candidate")]
    low, high = merged["ci95"]
    return {
        "scenarios": merged["scenarios"], "vehicles": merged["vehicles"],
        "merge_success": [round(merged[f"mean_{ref}"], 4), round(merged[f"mean_{new}"], 4)],
        "merge_success_difference": round(merged["mean"], 4),
        "merge_success_difference_95": [round(low, 4), round(high, 4)],
        "median_time_to_merge_s": [round(m, 2) for m in medians],
        "paired_time_to_merge_difference_s": round(timed["mean"], 2),
        "paired_time_to_merge_difference_95": [round(v, 2) for v in timed["ci95"]],
        "at_fault_contacts": faults,
        "failsafe_steps": [int(rows[tag]["failsafe_steps"].sum()) for tag in ("reference", "candidate")],
        **{key: [times(steps[steps["forecaster"] == f"{name}@{tag}"], key) for tag in ("reference", "candidate")]
           for key in ("plan_ms", "step_ms")},
        "equivalent": bool(-MERGE_MARGIN <= low and high <= MERGE_MARGIN
                           and abs(medians[1] - medians[0]) <= TIME_MARGIN_S and faults[1] <= faults[0]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("reference", type=Path, help="The study planned with the reference solver.")
    parser.add_argument("candidate", type=Path, help="The same scenarios planned with the candidate solver.")
    args = parser.parse_args()
    (ref_outcomes, ref_steps), (new_outcomes, new_steps) = tables(args.reference, "reference"), tables(
        args.candidate, "candidate")
    outcomes, steps = pd.concat([ref_outcomes, new_outcomes]), pd.concat([ref_steps, new_steps])
    names = sorted({f.split("@")[0] for f in ref_outcomes["forecaster"]}
                   & {f.split("@")[0] for f in new_outcomes["forecaster"]})
    if not names:
        raise SystemExit("the two studies share no forecaster")
    solvers = [json.loads((study / "study.json").read_text(encoding="utf-8"))["params"]["mpc"]["solver"]
               for study in (args.reference, args.candidate)]
    by_forecaster = {name: compare(outcomes, steps, name) for name in names}
    print(json.dumps({"benchmark": "solver_equivalence", **machine(), "solvers": solvers,
                      "margins": {"merge_success": MERGE_MARGIN, "median_time_to_merge_s": TIME_MARGIN_S},
                      "forecasters": by_forecaster,
                      "equivalent": all(v["equivalent"] for v in by_forecaster.values())}, indent=2, default=float))


if __name__ == "__main__":
    main()
