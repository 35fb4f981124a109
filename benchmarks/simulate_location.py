"""Wall time of simulating and writing recorded minutes of one merge site (prints JSON).

Usage: python benchmarks/simulate_location.py [--site straight-long] [--minutes 10]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from machine import machine
from povl.sim import SITES, RecordingSpec, TrafficSpec, simulate_recording


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--site", choices=sorted(SITES), default="straight-long")
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--main-flow", type=float, default=1400.0, help="veh/h/lane")
    parser.add_argument("--ramp-flow", type=float, default=700.0, help="veh/h")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    spec = RecordingSpec(1, args.site, TrafficSpec(args.main_flow, args.ramp_flow), args.minutes * 60.0, args.seed)
    with tempfile.TemporaryDirectory(prefix="povl_bench_") as tmp:
        start = time.perf_counter()
        summary = simulate_recording(spec, Path(tmp))
        wall = time.perf_counter() - start
        size = sum(f.stat().st_size for f in Path(tmp).rglob("*") if f.is_file())
    print(json.dumps({
        "benchmark": "simulate_location", **machine(),
        "site": args.site,
        "recorded_minutes": args.minutes,
        "main_flow_veh_h_lane": args.main_flow,
        "ramp_flow_veh_h": args.ramp_flow,
        "wall_s": round(wall, 2),
        "stages_s": summary["timing_s"],
        "tracks": summary["tracks"],
        "rows": summary["rows"],
        "merges": summary["merges"],
        "output_mb": round(size / 2**20, 1),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
    }, indent=2))


if __name__ == "__main__":
    main()
