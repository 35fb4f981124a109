"""Training throughput (samples per second) of the presets on the prepared default benchmark (prints JSON).

Usage: python benchmarks/train_throughput.py [--data povl_data/prepared] [--iterations 30]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

from machine import machine
from povl.models import MODEL_PRESETS, TRAIN_PRESETS
from povl.train import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data", type=Path, default=Path("povl_data") / "prepared")
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--presets", nargs="+", default=["small", "paper"])
    args = parser.parse_args()
    results = []
    for preset in args.presets:
        config = dataclasses.replace(TRAIN_PRESETS[preset], max_iterations=args.iterations,
                                     val_every=10 * args.iterations, val_samples=256)
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            train(args.data, Path(tmp) / "run", MODEL_PRESETS[preset], config, progress=False)
            wall = time.perf_counter() - start
        results.append({"preset": preset, "batch_size": config.batch_size, "iterations": args.iterations,
                        "wall_s": round(wall, 1),
                        "samples_per_s": round(config.batch_size * args.iterations / wall, 1)})
    print(json.dumps({"benchmark": "train_throughput", **machine(), "results": results}, indent=2))


if __name__ == "__main__":
    main()
