"""Time of the whole ``MPCPlanner.plan()`` call per planning step on synthetic scenes (prints JSON).

One process with one BLAS/OpenMP thread. Closed loops at 5 Hz of the planner (horizon 25 x 0.2 s,
warm-started): lane keeping on an empty road, braking behind a stopped vehicle (the safe mode's
leader constraint), and a merge into a 60 m gap between two cars, for each mode (``safe``,
``paper``) and solver (``ipopt``, ``sqp``, ``rti``), each ``--repeats`` times (timings as min / median /
max over the repeats). ``plan_*`` is the whole call (linearisation along the previous plan,
parameters, solve, fallback), ``solve_*`` the solver alone; ``rti_fallbacks`` the real-time
iteration's QPs that failed (IPOPT planned those steps). Budget: median 20 ms, p95 50 ms for the
whole call (the real-time iteration's: median 3 ms, p95 10 ms).

Usage: python benchmarks/mpc_solve.py [--solvers ipopt sqp rti] [--repeats N]
"""

from __future__ import annotations

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse  # noqa: E402
import json  # noqa: E402

import numpy as np  # noqa: E402

from machine import machine  # noqa: E402
from povl.closed_loop.scenario_runner import ClosedLoop, ClosedLoopParams  # noqa: E402
from povl.plan.mpc import SOLVERS, MPCParams  # noqa: E402

DT, H, STEPS = 0.2, 25, 50
T = DT * np.arange(1, H + 1)


def closed_loop(params: MPCParams, x0: list[float], scene, speed: float, markings: list[float],
                bounds: tuple[float, float], target_y: float) -> dict[str, list]:
    """Run one scene; ``scene(k, x)`` gives the obstacles ``(M, H, 2)`` and the leader limit at step ``k``."""
    loop = ClosedLoop(ClosedLoopParams(mpc=params))
    x, u = np.asarray(x0, float), np.zeros(2)
    out: dict[str, list] = {"plan": [], "solve": [], "failsafe": [], "solved": [], "rti_fallbacks": []}
    for k in range(STEPS):
        obstacles, lead = scene(k, x)
        result = loop.planner.plan(x, u, obstacles, markings, bounds, target_y, speed, leader_limit=lead)
        out["plan"].append(result.plan_time_s)
        out["solve"].append(result.solve_time_s)
        out["failsafe"].append(result.failsafe)
        out["solved"].append(result.solved)
        u = result.control
        x = loop.advance(x, u, 0.0)
    out["rti_fallbacks"].append(loop.planner.rti_fallbacks)
    return out


def scenes() -> dict:
    """The three synthetic scenes as ``(x0, scene, speed, markings, bounds, target_y)``."""
    def empty(k, x):
        return np.zeros((0, H, 2)), None

    def stopped(k, x):
        return np.tile([[80.0, 1.75]], (H, 1))[None], np.full(H, 80.0 - 4.7 - 2.0)

    def gap(k, x):
        t0 = k * DT
        cars = np.stack([np.stack([off + 22.0 * (t0 + T), np.full(H, 1.75)], axis=1) for off in (30.0, -30.0)])
        return cars, None

    return {
        "lane_keeping": ([0, 23, 1.2, 0, 0, 0], empty, 25.0, [0.0, 3.5], (-1.75, 5.25), 1.75),
        "stopped_vehicle": ([0, 20, 1.75, 0, 0, 0], stopped, 20.0, [0.0, 3.5], (-1.75, 5.25), 1.75),
        "merge_into_gap": ([0, 22, -1.75, 0, 0, 0], gap, 22.0, [0.0], (-3.5, 3.5), 1.75),
    }


def summary(runs: dict[str, dict[str, list]]) -> dict:
    plan = np.concatenate([r["plan"] for r in runs.values()]) * 1000.0
    solve = np.concatenate([r["solve"] for r in runs.values()]) * 1000.0
    return {
        "steps": len(plan),
        "plan_median_ms": round(float(np.median(plan)), 2), "plan_p95_ms": round(float(np.percentile(plan, 95)), 2),
        "plan_max_ms": round(float(plan.max()), 2),
        "solve_median_ms": round(float(np.median(solve)), 2),
        "solve_p95_ms": round(float(np.percentile(solve, 95)), 2),
        "solver_failures": int(sum(not s for r in runs.values() for s in r["solved"])),
        "failsafe_steps": int(sum(sum(r["failsafe"]) for r in runs.values())),
        "rti_fallbacks": int(sum(sum(r["rti_fallbacks"]) for r in runs.values())),
        "per_scene_plan_median_ms": {n: round(float(np.median(r["plan"])) * 1000.0, 2) for n, r in runs.items()},
    }


def spread(repeats: list[dict]) -> dict:
    """Each timing of the repeats' summaries as min / median / max, their counts summed (the per-scene
    medians are the first repeat's)."""
    out = dict(repeats[0])
    for key, first in repeats[0].items():
        values = [r[key] for r in repeats]
        if key.endswith("_ms") and not isinstance(first, dict):
            out[key] = {"min": min(values), "median": round(float(np.median(values)), 2), "max": max(values)}
        elif isinstance(first, int):
            out[key] = sum(values)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--solvers", nargs="+", choices=list(SOLVERS), default=list(SOLVERS))
    parser.add_argument("--repeats", type=int, default=3, help="Runs of every scene per mode and solver.")
    args = parser.parse_args()
    results = {}
    stdout = os.dup(1)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)  # qpOASES prints its licence banner from C on every construction
        try:
            for mode in ("safe", "paper"):
                for solver in args.solvers:
                    params = MPCParams(mode=mode, solver=solver)
                    repeats = [summary({name: closed_loop(params, *scene) for name, scene in scenes().items()})
                               for _ in range(args.repeats)]
                    results[f"{mode}/{solver}"] = spread(repeats)
        finally:
            os.dup2(stdout, 1)
            os.close(stdout)
    print(json.dumps({"benchmark": "mpc_plan", **machine(), "threads": 1, "repeats": args.repeats,
                      "results": results}, indent=2))


if __name__ == "__main__":
    main()
