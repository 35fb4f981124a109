"""Multimodal scores on a prepared folder's test split (prints JSON): minADE_K, minFDE_K, miss rate,
mixture NLL and the top mode's calibration of K-mode checkpoints, against K samples drawn from each
unimodal forecaster (POVL checkpoints, CV and LS fitted on the train split of --fit-on), with 95 %
bootstrap intervals over test tracks and paired differences to the first unimodal checkpoint.

The neural models are scored before their evidence guard (it acts on the moment-matched forecast
only), in the path frame (:mod:`povl.eval.multimodal`). ``by_manoeuvre`` splits minFDE_K and the NLL
by what the vehicle did: *changes lane* when its recorded future moves at least ``LANE_CHANGE_D``
(half a lane) sideways from its path within the horizon, else *keeps lane*.

Usage:
    python benchmarks/multimodal.py --data povl_data/prepared-combined --model POVL=checkpoints/small \
        --model POVL-K6=runs/small-k6/best --samples 6 --max-samples 30000
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from machine import machine
from povl.eval.evaluate import TRACK_CODE, bootstrap_weights, calibration_batch, parse_model_specs
from povl.eval.multimodal import (
    INTERVAL_SCORES,
    ModeScores,
    bootstrap_mean,
    reliability_table,
    score_modes,
    score_samples,
)
from povl.features import FeatureConfig, open_prepared
from povl.features.split_samples import SplitSamples
from povl.models import KinematicPredictor, LinearResidualPredictor, load_checkpoint, require_matching_features
from povl.models.predictor import gaussian_params

CHUNK = 4096
LANE_CHANGE_D = 1.75  # [m] a future that moves this far sideways from its path within 5 s changes lane


@torch.inference_mode()
def checkpoint_modes(folder: Path, manifest: dict, observation: np.ndarray, padding: np.ndarray
           ) -> tuple[torch.Tensor, torch.Tensor]:
    model, meta = load_checkpoint(folder)
    require_matching_features(meta, manifest, folder)
    model.eval()
    parts = [model.forward_modes(torch.from_numpy(observation[i : i + CHUNK]), torch.from_numpy(padding[i : i + CHUNK]))
             for i in range(0, len(observation), CHUNK)]
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--fit-on", type=Path, default=None,
                        help="Fit CV's and LS's error scales here (default: --data).")
    parser.add_argument("--model", action="append", required=True, metavar="NAME=CHECKPOINT")
    parser.add_argument("--samples", type=int, default=6,
                        help="K: modes compared, samples drawn from unimodal forecasts.")
    parser.add_argument("--max-samples", type=int, default=30_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    manifest, recordings = open_prepared(args.data)
    config = FeatureConfig.from_json(manifest["config"])
    tests = [r for r in recordings if r.split == "test"]
    split = SplitSamples(tests, config)
    chosen = np.sort(np.random.default_rng([args.seed, 11]).choice(len(split), min(args.max_samples, len(split)),
                                                                     replace=False))
    batch, _ = split.batch(chosen)
    which, rows = split.current_rows(chosen)
    track = np.array([r.recording_id for r in tests], np.int64)[which] * TRACK_CODE
    for position in np.unique(which):  # one gather per recording
        track[which == position] += np.asarray(tests[position].arrays["track_id"])[rows[which == position]]
    _, track_index = np.unique(track, return_inverse=True)
    weights = bootstrap_weights(int(track_index.max()) + 1, np.random.default_rng([args.seed, 17]))
    target = torch.from_numpy(batch.future)

    scores: dict[str, ModeScores] = {}
    kinds: dict[str, str] = {}
    _, fit_recordings = (manifest, recordings) if args.fit_on is None else open_prepared(args.fit_on)
    calib = calibration_batch(fit_recordings, config, args.seed)
    dt = 1.0 / config.sample_rate_hz
    cv = KinematicPredictor("cv", config.horizon, dt)
    cv.calibrate(calib)
    ls = LinearResidualPredictor(config.horizon, dt)
    ls.fit(calib)
    for name, predictor in (("CV", cv), ("LS", ls)):
        prediction = predictor.predict(batch)
        params = torch.from_numpy(gaussian_params(prediction.mean, prediction.cov))
        scores[name] = score_samples(params, target, args.samples, args.seed)
        kinds[name] = f"{args.samples} samples of its Gaussian"
    reference = None
    for name, folder in parse_model_specs(args.model).items():
        modes, log_prob = checkpoint_modes(Path(folder), manifest, batch.observation, batch.padding_mask)
        if modes.shape[1] == 1:
            scores[name] = score_samples(modes[:, 0], target, args.samples, args.seed)
            kinds[name] = f"{args.samples} samples of its Gaussian"
            reference = reference or name
        else:
            scores[name] = score_modes(modes, log_prob, target)
            kinds[name] = f"its {modes.shape[1]} modes"
    changes_lane = np.abs(batch.future[..., 1]).max(axis=1) >= LANE_CHANGE_D
    groups = {"keeps_lane": ~changes_lane, "changes_lane": changes_lane}
    results = {}
    for name, score in scores.items():
        entry = {"scored_by": kinds[name], **{k: round(v, 4) for k, v in score.means().items()},
                 "intervals": {k: [round(x, 4) for x in bootstrap_mean(getattr(score, k), track_index, weights)]
                               for k in INTERVAL_SCORES}}
        entry["by_manoeuvre"] = {
            group: {"samples": int(rows.sum()),
                    **{k: {"mean": round(float(getattr(score, k)[rows].mean()), 4),
                           "interval": [round(x, 4) for x in bootstrap_mean(getattr(score, k)[rows], track_index[rows],
                                                                            weights)]}
                       for k in ("min_fde", "nll")}}
            for group, rows in groups.items() if rows.any()}
        if score.top_probability is not None and score.top_is_best is not None:
            entry["reliability"] = reliability_table(score.top_probability, score.top_is_best)
        if reference is not None and name != reference:
            base = scores[reference]
            entry[f"minus_{reference}"] = {
                k: [round(x, 4) for x in bootstrap_mean(getattr(score, k) - getattr(base, k), track_index, weights)]
                for k in INTERVAL_SCORES}
        results[name] = entry
    print(json.dumps({"benchmark": "multimodal", **machine(), "data": str(args.data), "samples": len(chosen),
                      "tracks": int(track_index.max()) + 1, "k": args.samples, "results": results}, indent=2))


if __name__ == "__main__":
    main()
