"""``povl demo`` end to end from nothing, on the default benchmark (prints JSON).

Runs the demo in an empty working directory, so the default benchmark is simulated and prepared
from scratch (nothing cached), then reports every stage's wall time from the run's ``timings.json``.

Usage: python benchmarks/demo.py [--workdir DIR] [-- extra povl demo options]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from machine import machine


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, default=None, help="Run here (default: a temporary folder).")
    parser.add_argument("extra", nargs="*", help="Further options for povl demo.")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.workdir or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "povl", "demo", *args.extra], cwd=workdir, check=True,
                       stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - start
        timings = json.loads((workdir / "runs" / "demo" / "timings.json").read_text())
    print(json.dumps({
        "benchmark": "demo", **machine(),
        "wall_s": round(wall, 1),
        "wall_min": round(wall / 60.0, 2),
        "stages": {s["stage"]: {"status": s["status"], "seconds": round(s["seconds"], 1)} for s in timings["stages"]},
    }, indent=2))


if __name__ == "__main__":
    main()
