"""Size and build time of a ``povl view`` page for a 20-minute recording with one model's forecasts (prints JSON).

The recording is highD-format, ``shared/tools/make_highd.py --minutes 20 --seed 42`` (both driving
directions), forecast with ``povl predict --model checkpoints/small``; the page is built with the
defaults (vehicles at 5 Hz, forecasts kept at 1 Hz, every second of their horizon). The budget is
25 MB.

Usage: python benchmarks/view_size.py [--workdir DIR] [--minutes 20]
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

REPO = Path(__file__).resolve().parents[1]
MAKE_HIGHD = REPO.parent / "shared" / "tools" / "make_highd.py"
BUDGET_BYTES = 25_000_000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, default=None, help="Keep the files here (default: a temporary folder).")
    parser.add_argument("--minutes", type=float, default=20.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.workdir or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        tracks = work / "01_tracks.csv"
        if not tracks.is_file():
            subprocess.run([sys.executable, str(MAKE_HIGHD), "--out", str(work), "--minutes", f"{args.minutes:g}",
                            "--seed", "42"], check=True, stdout=subprocess.DEVNULL)
        forecasts = work / "forecasts.parquet"
        if not forecasts.is_file():
            subprocess.run([sys.executable, "-m", "povl", "predict", str(tracks), "--model",
                            str(REPO / "checkpoints" / "small"), "--out", str(forecasts), "--json"], check=True,
                           stdout=subprocess.DEVNULL)
        from povl.view import build_view

        start = time.perf_counter()
        summary = build_view(tracks, work / "view.html", [forecasts])
        seconds = time.perf_counter() - start
    print(json.dumps({
        "benchmark": "view_size", **machine(), "minutes": args.minutes, "frames": summary["frames"],
        "vehicles": summary["vehicles"], "bytes": summary["bytes"], "megabytes": round(summary["bytes"] / 1e6, 2),
        "budget_megabytes": BUDGET_BYTES / 1e6, "within_budget": summary["bytes"] <= BUDGET_BYTES,
        "build_s": round(seconds, 1),
    }, indent=2))


if __name__ == "__main__":
    main()
