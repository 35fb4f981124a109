"""One streaming step: a frame of tracked vehicles in, every vehicle's forecast out (prints JSON).

Streams a real recording through :class:`povl.online.OnlineScene` at the recording's rate and,
at every sample step, predicts all vehicles observed for two steps or more with the committed
``small`` checkpoint; a step is ``scene.update`` (placing every vehicle on its road, the 38
features, the observation buffers) plus the predictor call plus the Cartesian conversion of the
forecasts. Reported: the median and 95th percentile over the sample steps with 56-72 vehicles on
the road (64 +- 8), and the features' share. Default recording: wide-benchmark recording 21
(about 90 vehicles per frame; ``povl simulate --wide 1`` writes it).

By default the ``small`` checkpoint runs in PyTorch and, exported to a temporary ONNX file, in
ONNX Runtime (fp32).

Usage: python benchmarks/streaming.py [--tracks CSV] [--model CHECKPOINT_OR_ONNX ...]
"""

from __future__ import annotations

import os

# one OpenBLAS thread: numpy's BLAS threads otherwise spin between calls and take the cores from
# PyTorch's (the features' numpy work runs between predictions); set before numpy is imported
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from machine import machine
from povl.data import read_recording
from povl.features import FeatureConfig
from povl.online import OnlineScene, recording_frames
from povl.online.forecast import forecast, load_predictor

DEFAULT_TRACKS = Path("povl_data/benchmark-wide/data/21_tracks.csv")
VEHICLES, SPREAD = 64, 8


def run(tracks: Path, model: Path, max_ticks: int) -> dict[str, object]:
    """Time every sample step of the first ``max_ticks`` of ``tracks``."""
    predictor, meta = load_predictor(model)
    config = FeatureConfig.from_json(meta["features"])
    recording = read_recording(tracks)
    scene = OnlineScene.for_recording(recording, config)
    totals, features, counts = [], [], []
    for frame in recording_frames(recording, scene.frame_step):
        start = time.perf_counter()
        observations = scene.update(frame)
        middle = time.perf_counter()
        if observations is not None and observations.ready.any():
            forecast([observations], predictor, scene)
        end = time.perf_counter()
        totals.append(end - start)
        features.append(middle - start)
        counts.append(len(frame))
        if len(totals) >= max_ticks:
            break
    counts_a = np.asarray(counts)
    chosen = np.abs(counts_a - VEHICLES) <= SPREAD
    total_ms, feature_ms = np.asarray(totals)[chosen] * 1e3, np.asarray(features)[chosen] * 1e3
    return {
        "model": str(model), "predictor": predictor.name, "tracks": str(tracks), "ticks": len(totals),
        "ticks_timed": int(chosen.sum()), "vehicles_median": float(np.median(counts_a[chosen])),
        "step_ms_median": round(float(np.median(total_ms)), 2),
        "step_ms_p95": round(float(np.percentile(total_ms, 95)), 2),
        "features_ms_median": round(float(np.median(feature_ms)), 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--tracks", type=Path, default=DEFAULT_TRACKS)
    parser.add_argument("--model", type=Path, action="append", default=None,
                        help="checkpoint folder or .onnx file (repeatable; default checkpoints/small)")
    parser.add_argument("--max-ticks", type=int, default=1500)
    args = parser.parse_args()
    if not args.tracks.is_file():
        raise SystemExit(f"{args.tracks} is missing: run `povl simulate --wide 1` first")
    torch.set_num_threads(2)
    if args.model is not None:
        results = [run(args.tracks, model, args.max_ticks) for model in args.model]
    else:  # PyTorch first, before ONNX Runtime has any thread in the process
        results = [run(args.tracks, Path("checkpoints/small"), args.max_ticks)]
        with tempfile.TemporaryDirectory() as folder:
            from povl.models import load_checkpoint
            from povl.models.export import export_onnx

            onnx_file = Path(folder) / "small.onnx"
            export_onnx(*load_checkpoint("checkpoints/small"), onnx_file)
            results.append(run(args.tracks, onnx_file, args.max_ticks))
    print(json.dumps({"benchmark": "streaming", **machine(), "threads": torch.get_num_threads(),
                      "budget_ms": 10.0, "results": results}, indent=2))


if __name__ == "__main__":
    main()
