"""What a sigma calibration can and cannot buy: one checkpoint, calibrations fitted on different
validation sets, their 1-sigma / 2-sigma ellipse coverage and NLL on test sets (prints JSON).

The model is run once without its calibration on every set; each calibration (per-step factor and
floor, :func:`povl.train.validation.fit_sigma_calibration`) is then applied to the same outputs:

* ``checkpoint``: the one the checkpoint carries (fitted during training);
* ``augmented_val``: fitted on ``--augmented``'s val split (the tracking-noise augmented tracks);
* ``recorded_val``: fitted on ``--recorded``'s val split (the same recordings as they are);
* ``worst_of_both``: the fit whose worse val set comes closest
  (:func:`povl.train.validation.fit_worst_case_calibration`).

Besides the ellipses, each axis's share within 1 and 2 of its sigmas (along the path, lateral)
shows where the shape differs from a Gaussian's.

Coverage and NLL are in the Frenet frame, as ``povl evaluate`` computes them. Val samples are a
seeded subset; test sets their own seeded subsets.

Usage:
    python benchmarks/calibration.py --model checkpoints/small --augmented povl_data/prepared-noise \\
        --recorded povl_data/prepared-combined \\
        --test highD=runs/foreign/prep-highd_20min --test weaving=runs/foreign/prep-weaving_20min
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from machine import machine
from povl.eval.metrics import gaussian_nll
from povl.models import load_checkpoint
from povl.train.recalibrate import Outputs, calibrated_covariance, ellipse_shares, uncalibrated_outputs
from povl.train.validation import IDEAL_COVERAGE, fit_sigma_calibration, fit_worst_case_calibration

HORIZON_STEPS = [5, 10, 15, 20, 25]  # 1 ... 5 s at 5 Hz


def scored(outputs: Outputs, factor: np.ndarray, floor: np.ndarray, scale: np.ndarray) -> dict[str, object]:
    """NLL, ellipse coverage and per-axis coverage of ``outputs`` under the calibration ``(factor, floor)``
    ``(H,)``; a Gaussian holds 68.3 % / 95.4 % of each axis within 1 / 2 of its sigmas."""
    error = outputs[0]
    cov = calibrated_covariance(outputs, factor, floor, scale)
    steps = [k - 1 for k in HORIZON_STEPS]
    inside = [share[steps] for share in ellipse_shares(outputs, factor, floor, scale)]
    worst = max(float(np.max(np.abs(share - ideal))) for share, ideal in zip(inside, IDEAL_COVERAGE, strict=True))
    z = np.abs(error[:, steps]) / np.sqrt(np.stack([cov[:, steps, 0, 0], cov[:, steps, 1, 1]], axis=-1))
    per_axis = {f"{axis}_within_{k}sigma": np.round(np.mean(z[..., a] <= k, axis=0), 3).tolist()
                for a, axis in enumerate(("along_path", "lateral")) for k in (1, 2)}
    return {"nll": round(gaussian_nll(np.zeros_like(error), cov, error), 3),
            "within_1sigma": [round(float(v), 3) for v in inside[0]],
            "within_2sigma": [round(float(v), 3) for v in inside[1]],
            "worst_deviation_points": round(100 * worst, 1), "within_10_points": worst <= 0.10, **per_axis}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True)
    parser.add_argument("--augmented", required=True, help="Prepared folder with --train-noise (its val split).")
    parser.add_argument("--recorded", required=True, help="The same recordings prepared as they are.")
    parser.add_argument("--test", action="append", default=[], metavar="NAME=FOLDER",
                        help="More test splits to score (the --recorded folder's is always scored).")
    parser.add_argument("--val-samples", type=int, default=30_000)
    parser.add_argument("--test-samples", type=int, default=60_000)
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args()
    tests = {"test split": args.recorded}
    for item in args.test:
        name, sep, folder = item.partition("=")
        if not sep or not Path(folder).is_dir():
            sys.exit(f"--test {item}: NAME=FOLDER with an existing folder expected")
        tests[name] = folder
    torch.set_num_threads(1)
    model, _ = load_checkpoint(args.model)
    model.eval()
    committed = model.sigma_calibration.double().numpy().copy(), model.sigma_floor.double().numpy().copy()
    scale = model.target_scale.double().numpy()
    augmented, _ = uncalibrated_outputs(model, args.augmented, "val", args.val_samples, args.seed)
    recorded, _ = uncalibrated_outputs(model, args.recorded, "val", args.val_samples, args.seed)
    calibrations = {
        "checkpoint": committed,
        "augmented_val": fit_sigma_calibration(*augmented, scale),
        "recorded_val": fit_sigma_calibration(*recorded, scale),
        "worst_of_both": fit_worst_case_calibration([augmented, recorded], scale),
    }
    outputs = {name: uncalibrated_outputs(model, folder, "test", args.test_samples, args.seed)[0]
               for name, folder in tests.items()}
    results = {name: {"factor": [round(float(factor[k - 1]), 3) for k in HORIZON_STEPS],
                      "floor": [round(float(floor[k - 1]), 3) for k in HORIZON_STEPS],
                      **{test: scored(out, factor, floor, scale) for test, out in outputs.items()}}
               for name, (factor, floor) in calibrations.items()}
    print(json.dumps({"benchmark": "calibration", "machine": machine(), "model": args.model,
                      "horizons_s": [k / 5 for k in HORIZON_STEPS], "ideal": IDEAL_COVERAGE,
                      "val_samples": args.val_samples, "test_samples": args.test_samples,
                      "calibrations": results}, indent=1))


if __name__ == "__main__":
    main()
