"""Wall time of the planning study (``povl plan``) on the prepared default benchmark (prints JSON).

Runs every scenario of the test recordings (or ``--max-scenarios`` of them) with GT, CV and POVL
predictions in a process pool and reports the wall time, the scenarios per second, the MPC solve
times, the whole ``plan()`` call and the EV's whole step (perception, forecasting every perceived
vehicle, planning) over all real closed-loop steps.

Usage: python benchmarks/plan_study.py [--max-scenarios N] [--workers N] [--solver ipopt|sqp|rti] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import pandas as pd

from machine import machine
from povl.defaults import DEFAULT_CHECKPOINT, DEFAULT_PREPARED_DIR
from povl.plan.mpc import SOLVERS
from povl.study.config import planner_settings
from povl.study.runner import run_study


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prepared", type=Path, default=DEFAULT_PREPARED_DIR)
    parser.add_argument("--model", type=Path, default=DEFAULT_CHECKPOINT)
    parser.add_argument("--max-scenarios", type=int, default=None)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--solver", choices=list(SOLVERS), default="ipopt", help="The MPC's solver.")
    parser.add_argument("--out", type=Path, default=None, help="Keep the outputs here (default: a temporary folder).")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "planning"
        start = time.perf_counter()
        metrics = run_study(args.prepared, out, args.model, max_scenarios=args.max_scenarios, workers=args.workers,
                            params=planner_settings(solver=args.solver))
        wall = time.perf_counter() - start
        steps = pd.read_csv(out / "steps.csv")
    print(json.dumps({
        "benchmark": "plan_study", **machine(),
        "solver": args.solver,
        "scenarios": metrics["scenarios"],
        "forecasters": metrics["forecasters"],
        "closed_loop_steps": len(steps),
        "wall_s": round(wall, 1),
        "scenarios_per_s": round(metrics["scenarios"] / wall, 3),
        "solve_median_ms": round(float(steps["solve_ms"].median()), 2),
        "solve_p95_ms": round(float(steps["solve_ms"].quantile(0.95)), 2),
        "plan_median_ms": round(float(steps["plan_ms"].median()), 2),
        "plan_p95_ms": round(float(steps["plan_ms"].quantile(0.95)), 2),
        # the EV's whole step: perception, forecasting every perceived vehicle, planning
        "step_median_ms": round(float(steps["step_ms"].median()), 2),
        "step_p95_ms": round(float(steps["step_ms"].quantile(0.95)), 2),
        "step_p95_ms_by_forecaster": {name: round(float(group["step_ms"].quantile(0.95)), 2)
                                      for name, group in steps.groupby("forecaster")},
        "solver_failures": int((~steps["solved"].astype(bool)).sum()),
        "failsafe_steps": int(steps["failsafe"].astype(bool).sum()),
        "at_fault_collisions": {row["forecaster"]: row["at_fault"] for row in metrics["summary"]},
    }, indent=2))


if __name__ == "__main__":
    main()
