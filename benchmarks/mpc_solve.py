"""MPC solve time per planning step on synthetic scenes (prints JSON).

Closed loops at 5 Hz of the planner (horizon 25 x 0.2 s, IPOPT through CasADi, warm-started):
lane keeping on an empty road, a stopped vehicle ahead, and a merge into a 60 m gap between two
cars. Reports the median and 95th percentile over all steps.

Usage: python benchmarks/mpc_solve.py
"""

from __future__ import annotations

import json

import numpy as np

from machine import machine
from povl.plan import MPCPlanner, VehicleParams, rk4_step

DT = 0.2


def closed_loop(x0, obstacles, steps, speed, markings, bounds, target_y):
    planner = MPCPlanner()
    step = rk4_step(VehicleParams(), DT)
    x, u, times = np.asarray(x0, float), np.zeros(2), []
    for k in range(steps):
        result = planner.plan(x, u, obstacles(k), markings, bounds, target_y, speed)
        times.append(result.solve_time_s)
        u = result.control
        x = np.asarray(step(x, u)).ravel()
    return times, planner.failures


def main() -> None:
    horizon_t = DT * np.arange(1, 26)

    def gap(k: int) -> np.ndarray:
        t0 = k * DT
        return np.stack([np.stack([off + 22.0 * (t0 + horizon_t), np.full(25, 1.75)], axis=1) for off in (30.0, -30.0)])

    scenes = {
        "lane_keeping": closed_loop([0, 23, 1.2, 0, 0, 0], lambda k: np.zeros((0, 25, 2)), 50, 25.0,
                                    [0.0, 3.5], (-1.75, 5.25), 1.75),
        "stopped_vehicle": closed_loop([0, 20, 1.75, 0, 0, 0], lambda k: np.tile([[80.0, 1.75]], (25, 1))[None],
                                       50, 20.0, [0.0, 3.5], (-1.75, 5.25), 1.75),
        "merge_into_gap": closed_loop([0, 22, -1.75, 0, 0, 0], gap, 50, 22.0, [0.0], (-3.5, 3.5), 1.75),
    }
    all_times = np.concatenate([np.array(t) for t, _ in scenes.values()]) * 1000.0
    print(json.dumps({
        "benchmark": "mpc_solve", **machine(),
        "steps": len(all_times),
        "median_ms": round(float(np.median(all_times)), 2),
        "p95_ms": round(float(np.percentile(all_times, 95)), 2),
        "max_ms": round(float(all_times.max()), 2),
        "failures": int(sum(f for _, f in scenes.values())),
        "per_scene_median_ms": {name: round(float(np.median(t)) * 1000.0, 2) for name, (t, _) in scenes.items()},
    }, indent=2))


if __name__ == "__main__":
    main()
