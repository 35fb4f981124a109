"""Frenet transform throughput, both directions, and round-trip error (prints JSON).

A curved 1.2 km reference path (radius 650 m, a vertex every 2 m, like the generated sites) and
points up to 40 m off it.

Usage: python benchmarks/frenet.py [--points 2000000]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from povl.road import ReferencePath


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--points", type=int, default=2_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    theta = np.linspace(0.0, 1200.0 / 650.0, 601)
    path = ReferencePath(np.stack([650.0 * np.sin(theta), 650.0 * (1 - np.cos(theta))], axis=1), s_origin=600.0)
    rng = np.random.default_rng(0)
    s = rng.uniform(path.s_start, path.s_end, args.points)
    d = rng.uniform(-40.0, 40.0, args.points)
    path.to_frenet(*path.to_cartesian(s[:50_000], d[:50_000]))  # builds the lookup grid once
    to_frenet, to_cartesian = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        x, y = path.to_cartesian(s, d)
        t1 = time.perf_counter()
        s2, d2 = path.to_frenet(x, y)
        t2 = time.perf_counter()
        to_cartesian.append(t1 - t0)
        to_frenet.append(t2 - t1)
    x2, y2 = path.to_cartesian(s2, d2)
    print(json.dumps({
        "benchmark": "frenet",
        "points": args.points,
        "to_frenet_points_per_s": round(args.points / min(to_frenet)),
        "to_cartesian_points_per_s": round(args.points / min(to_cartesian)),
        "round_trip_max_error_m": float(np.hypot(x2 - x, y2 - y).max()),
        "s_max_error_m": float(np.abs(s2 - s).max()),
    }, indent=2))


if __name__ == "__main__":
    main()
