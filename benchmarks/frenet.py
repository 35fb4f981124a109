"""Frenet transform throughput, both directions, and round-trip error (prints JSON).

A curved 1.2 km reference path (radius 650 m, a vertex every 2 m, like the generated sites) and
points up to 40 m off it; then the same number of points shared among several reference paths (the
carriageway plus its ramps' paths, as a site with several ramps has them: 60 % of the points on the
carriageway, the rest on the ramps), each point transformed in its own path's frame.

Usage: python benchmarks/frenet.py [--points 2000000] [--paths 5]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from machine import machine
from povl.road import ReferencePath


def arc(radius: float, length: float, start: tuple[float, float], heading: float) -> np.ndarray:
    """Vertices every 2 m along a circular arc of ``radius`` [m] (negative: right turn)."""
    s = np.linspace(0.0, length, int(length / 2.0) + 1)
    theta = heading + s / radius
    x = start[0] + radius * (np.sin(theta) - np.sin(heading))
    y = start[1] - radius * (np.cos(theta) - np.cos(heading))
    return np.stack([x, y], axis=1)


def timed(paths: list[ReferencePath], share: np.ndarray, points: int, repeats: int) -> dict[str, float]:
    """Throughput of ``to_frenet``/``to_cartesian`` over ``points`` spread over ``paths`` by ``share``."""
    rng = np.random.default_rng(0)
    counts = np.round(share / share.sum() * points).astype(int)
    groups = []
    for path, n in zip(paths, counts, strict=True):
        s = rng.uniform(path.s_start, path.s_end, n)
        d = rng.uniform(-40.0, 40.0, n)
        path.to_frenet(*path.to_cartesian(s[:50_000], d[:50_000]))  # builds the lookup grid once
        groups.append((path, s, d))
    to_frenet, to_cartesian, err = [], [], 0.0
    for _ in range(repeats):
        tf = tc = 0.0
        for path, s, d in groups:
            t0 = time.perf_counter()
            x, y = path.to_cartesian(s, d)
            t1 = time.perf_counter()
            s2, d2 = path.to_frenet(x, y)
            t2 = time.perf_counter()
            tc, tf = tc + t1 - t0, tf + t2 - t1
            x2, y2 = path.to_cartesian(s2, d2)
            err = max(err, float(np.hypot(x2 - x, y2 - y).max()))
        to_frenet.append(tf)
        to_cartesian.append(tc)
    total = int(counts.sum())
    return {"points": total, "to_frenet_points_per_s": round(total / min(to_frenet)),
            "to_cartesian_points_per_s": round(total / min(to_cartesian)), "round_trip_max_error_m": err}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--points", type=int, default=2_000_000)
    parser.add_argument("--paths", type=int, default=5, help="reference paths of the several-path run")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    main_vertices = arc(650.0, 1200.0, (0.0, 0.0), 0.0)
    main = ReferencePath(main_vertices, s_origin=600.0)
    ramps = []
    for k in range(args.paths - 1):  # ramps leave the carriageway at intervals and bend away from it
        at = main_vertices[60 + 120 * k]
        heading = float(main.heading_at(main.to_frenet(at[0], at[1])[0]))
        ramps.append(ReferencePath(arc(-250.0, 400.0, (at[0], at[1]), heading)))
    share = np.array([0.6, *([0.4 / max(len(ramps), 1)] * len(ramps))])
    print(json.dumps({
        "benchmark": "frenet",
        **machine(),
        "one_path": timed([main], np.array([1.0]), args.points, args.repeats),
        "several_paths": {"paths": len(ramps) + 1, **timed([main, *ramps], share, args.points, args.repeats)},
    }, indent=2))


if __name__ == "__main__":
    main()
