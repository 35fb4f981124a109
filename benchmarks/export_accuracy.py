"""Accuracy of the exported and reduced-precision POVL backends on the test split (prints JSON).

For a checkpoint (default: the committed ``checkpoints/small``) and a prepared folder, the Cartesian
RMSE at 1..5 s, at-step and cumulative (as ``povl evaluate`` computes them), of PyTorch (eager
``POVL.forward``), the precomputed-constant model (``FastPOVL``, float32 and bfloat16) and ONNX
Runtime fp32 and int8, on one seeded subset of the test samples (``povl evaluate``'s draw); the
relative change of the 5-s RMSE from PyTorch's and the largest deviation [m] of each backend's
predicted means (either axis) from PyTorch's.

Usage: python benchmarks/export_accuracy.py [--checkpoint checkpoints/small]
       [--data povl_data/prepared] [--samples 20000] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

from machine import machine
from povl.eval.evaluate import _test_data
from povl.eval.metrics import rmse_at_step, rmse_cumulative
from povl.features import FeatureConfig, make_batch, open_prepared
from povl.models import NeuralPredictor, load_checkpoint, require_matching_features
from povl.models.export import OnnxPredictor, export_onnx
from povl.models.fast import FastPOVL

REPO = Path(__file__).resolve().parents[1]
CHUNK = 8192


def squared_errors(predictors: dict, data: Path, meta: dict, folder: Path, samples: int, seed: int
                   ) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Per backend ``(S, H)`` squared Cartesian errors [m^2] and the largest mean deviation [m] from ``torch``."""
    manifest, recordings = open_prepared(data)
    require_matching_features(meta, manifest, folder)
    config = FeatureConfig.from_json(manifest["config"])
    squared: dict[str, list[np.ndarray]] = {name: [] for name in predictors}
    deviation = dict.fromkeys(predictors, 0.0)
    for _, rec, local, roads, _ in _test_data(manifest, recordings, config, samples, seed):
        a = rec.arrays
        for i in range(0, len(local), CHUNK):
            rows = np.asarray(a["sample_row"][local[i : i + CHUNK]])
            lengths = np.asarray(a["sample_len"][local[i : i + CHUNK]]).astype(np.int64)
            batch = make_batch(a["features"], a["frenet"], a["path"], rows, lengths, config)
            direction = np.asarray(a["direction"])[rows]
            truth = np.asarray(a["xy"])[rows[:, None] + np.arange(1, config.horizon + 1)[None, :]]
            reference = None
            for name, predictor in predictors.items():
                prediction = predictor.predict(batch)
                reference = prediction.mean if reference is None else reference
                deviation[name] = max(deviation[name], float(np.abs(prediction.mean - reference).max()))
                xy, _ = prediction.cartesian(batch, direction, roads)
                squared[name].append(((xy - truth) ** 2).sum(-1))
    return {name: np.concatenate(parts) for name, parts in squared.items()}, deviation


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--checkpoint", type=Path, default=REPO / "checkpoints" / "small")
    parser.add_argument("--data", type=Path, default=REPO / "povl_data" / "prepared")
    parser.add_argument("--samples", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model, meta = load_checkpoint(args.checkpoint)
    with tempfile.TemporaryDirectory() as tmp:
        paths = {p: Path(tmp) / f"povl_{p}.onnx" for p in ("fp32", "int8")}
        for precision, path in paths.items():
            export_onnx(model, meta, path, precision)
        predictors = {
            "torch": NeuralPredictor(model, name="torch"),
            "fast_fp32": NeuralPredictor(FastPOVL(model), name="fast_fp32"),
            "fast_bf16": NeuralPredictor(FastPOVL(model, torch.bfloat16), name="fast_bf16"),
            "onnx_fp32": OnnxPredictor(paths["fp32"], threads=args.threads),
            "onnx_int8": OnnxPredictor(paths["int8"], threads=args.threads),
        }
        squared, deviation = squared_errors(predictors, args.data, meta, args.checkpoint, args.samples, args.seed)
    steps = [round(t * meta["features"]["sample_rate_hz"]) for t in (1, 2, 3, 4, 5)]
    rmse = {name: rmse_at_step(se, steps) for name, se in squared.items()}
    cumulative = {name: rmse_cumulative(se, steps) for name, se in squared.items()}
    print(json.dumps({
        "benchmark": "export_accuracy", **machine(), "checkpoint": str(args.checkpoint), "data": str(args.data),
        "samples": len(squared["torch"]), "seed": args.seed, "horizons_s": [1, 2, 3, 4, 5],
        "rmse_at_step_m": rmse,
        "rmse_cumulative_m": cumulative,
        "rmse_5s_relative_change": {
            "at_step": {name: r[-1] / rmse["torch"][-1] - 1.0 for name, r in rmse.items()},
            "cumulative": {name: r[-1] / cumulative["torch"][-1] - 1.0 for name, r in cumulative.items()},
        },
        "max_mean_deviation_from_torch_m": deviation,
        "criterion": "int8 accepted when |relative change of the 5-s RMSE| <= 0.02",
    }, indent=2))


if __name__ == "__main__":
    main()
