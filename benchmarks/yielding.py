"""Does the lag vehicle yield? The probability forecasts give what it did, per outcome (prints JSON).

For every merge of a prepared folder's test recordings with a lag vehicle at its entry
(:mod:`povl.closed_loop.yielding`: yields = its speed falls >= 1 m/s below its kept speed within 3 s
of the merging vehicle's body reaching into its lane), each checkpoint forecasts the lag vehicle
from its observation at the entry: a K-mode model gives each outcome the summed probability of its
modes whose mean yields, a unimodal one the share of ``--samples`` trajectories drawn from its
Gaussian that yield (both before the evidence guard, as ``benchmarks/multimodal.py`` scores them);
CV and LS (their error scales and LS fitted on the train split of ``--fit-on``) are scored like
the unimodal model, by trajectories drawn from their Gaussians. Reported per outcome: events, the
mean probability of the true outcome with a 95 % bootstrap interval over merging vehicles, and the
share judged right (probability > 0.5).

Usage:
    python benchmarks/yielding.py --data povl_data/prepared-combined --model K1=checkpoints/small \
        --model K6=runs/mm/k6-wta/best
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from machine import machine
from multimodal import checkpoint_modes
from povl.closed_loop.yielding import lag_samples, outcome_probability
from povl.eval.evaluate import bootstrap_weights, calibration_batch, parse_model_specs
from povl.eval.multimodal import bootstrap_mean
from povl.features import FeatureConfig, open_prepared
from povl.models import KinematicPredictor, LinearResidualPredictor
from povl.models.mixture import sample_unimodal
from povl.models.predictor import gaussian_params


def summarise(probability: np.ndarray, yielded: np.ndarray, cluster: np.ndarray, seed: int) -> dict[str, object]:
    """Per outcome: events, mean probability of the true outcome [95 % interval], share judged right."""
    out: dict[str, object] = {}
    for label, rows in (("yields", yielded), ("does_not_yield", ~yielded), ("all", np.ones_like(yielded))):
        if not rows.any():
            out[label] = {"events": 0}
            continue
        _, index = np.unique(cluster[rows], return_inverse=True)
        weights = bootstrap_weights(int(index.max()) + 1, np.random.default_rng([seed, 29]))
        p = probability[rows]
        out[label] = {"events": int(rows.sum()), "merging_vehicles": int(index.max()) + 1,
                      "probability_of_truth": round(float(p.mean()), 4),
                      "interval": [round(x, 4) for x in bootstrap_mean(p, index, weights)],
                      "judged_right": round(float((p > 0.5).mean()), 4)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--fit-on", type=Path, default=None,
                        help="Fit CV's and LS's error scales and LS here (default: --data).")
    parser.add_argument("--model", action="append", required=True, metavar="NAME=CHECKPOINT")
    parser.add_argument("--samples", type=int, default=1000, help="Trajectories drawn from a unimodal forecast.")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    manifest, _ = open_prepared(args.data)
    config = FeatureConfig.from_json(manifest["config"])
    dt = 1.0 / config.sample_rate_hz
    lags = lag_samples(args.data)
    batch, yielded = lags.batch, lags.yielded
    _, fit_recordings = open_prepared(args.fit_on or args.data)
    calib = calibration_batch(fit_recordings, config, args.seed)
    cv = KinematicPredictor("cv", config.horizon, dt)
    cv.calibrate(calib)
    ls = LinearResidualPredictor(config.horizon, dt)
    ls.fit(calib)
    sampled = f"{args.samples} trajectories of its Gaussian"

    def samples_of(params: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        drawn = sample_unimodal(params.double(), args.samples, torch.Generator().manual_seed(args.seed))
        return drawn[..., 0].numpy(), np.full(drawn.shape[:2], 1.0 / args.samples)

    results: dict[str, object] = {}
    for name, predictor in (("CV", cv), ("LS", ls)):
        prediction = predictor.predict(batch)
        ds, weight = samples_of(torch.from_numpy(gaussian_params(prediction.mean, prediction.cov)))
        results[name] = {"scored_by": sampled, **summarise(outcome_probability(ds, weight, lags.speed, yielded, dt),
                                                           yielded, lags.cluster, args.seed)}
    for name, folder in parse_model_specs(args.model).items():
        modes, log_prob = checkpoint_modes(Path(folder), manifest, batch.observation, batch.padding_mask)
        if modes.shape[1] == 1:
            ds, weight = samples_of(modes[:, 0])
            scored_by = sampled
        else:
            ds, weight = modes[..., 0].double().numpy(), log_prob.double().exp().numpy()
            scored_by = f"its {modes.shape[1]} modes' means"
        probability = outcome_probability(ds, weight, lags.speed, yielded, dt)
        results[name] = {"scored_by": scored_by, **summarise(probability, yielded, lags.cluster, args.seed)}
    print(json.dumps({"benchmark": "yielding", **machine(), "data": str(args.data), "events": len(yielded),
                      "yielded": int(yielded.sum()), "median_gap_m": round(float(np.median(lags.gap)), 2),
                      "results": results}, indent=2))


if __name__ == "__main__":
    main()
