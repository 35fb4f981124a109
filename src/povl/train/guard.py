"""Fitting a trained POVL's evidence guard (:mod:`povl.models.guard`).

The guard's statistics come from the model's own training split: the least-squares residual
baseline and the range of its inputs, the mean and covariance of the evidence (current-step inputs
and encoder state) with the 99th percentile of its squared Mahalanobis distance (out of fold, by
track), and the lane-type pairs that occur. The validation split gives the weight ``w_0`` of the
linear model inside the training support: the grid value of lowest NLL on the val samples inside
it, with the model's calibration applied (the guard acts after it).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from povl.errors import PovlInputError
from povl.features import Batch, FeatureConfig, open_prepared
from povl.features.split_samples import SplitSamples
from povl.models import POVL, bivariate_nll, load_checkpoint, save_checkpoint
from povl.models.checkpoint import require_matching_features
from povl.models.guard import LEFT_TYPE, LINEAR_COLUMNS, N_LANE_TYPES, RIGHT_TYPE, widen
from povl.models.povl import evidence
from povl.models.predictor import LinearResidualPredictor

GUARD_SAMPLES = 20_000
SUPPORT_PERCENTILE = 99.0  # d^2 beyond this share of the training samples is outside the support
INPUT_RANGE_PERCENTILES = (0.1, 99.9)  # the training range of the linear model's inputs
SHRINKAGE = 1e-3  # ridge on the evidence covariance, relative to its mean variance
MIN_PAIR_SHARE = 1e-4  # a lane-type pair rarer than this in the training split counts as unseen
BASE_WEIGHTS = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5)
CHUNK = 4096


def unguarded_outputs(model: POVL, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """The model's calibrated, unguarded ``(N, H, 5)`` outputs and ``(N, n_score)`` evidence."""
    params, evidences = [], []
    active = model.guard.active
    model.guard.active = False
    model.eval()
    try:
        with torch.inference_mode():
            for i in range(0, len(batch.observation), CHUNK):
                obs = torch.from_numpy(batch.observation[i : i + CHUNK])
                mask = torch.from_numpy(batch.padding_mask[i : i + CHUNK])
                x = model.normalise(obs, mask)
                evidences.append(evidence(x, model.encode(x, mask)))
                params.append(model(obs, mask))
    finally:
        model.guard.active = active
    return torch.cat(params), torch.cat(evidences)


def _lane_pair_shares(samples: SplitSamples) -> NDArray[np.float64]:
    """``(16,)`` share of the split's samples at each (right, left) lane-type pair of their current step."""
    counts = np.zeros(N_LANE_TYPES * N_LANE_TYPES)
    for recording in samples.recordings:
        rows = np.asarray(recording.arrays["sample_row"])
        types = np.asarray(recording.arrays["features"][rows][:, [RIGHT_TYPE, LEFT_TYPE]])
        types = np.clip(np.rint(types), 0, N_LANE_TYPES - 1).astype(np.int64)
        counts += np.bincount(types[:, 0] * N_LANE_TYPES + types[:, 1], minlength=N_LANE_TYPES**2)
    return counts / max(counts.sum(), 1.0)


def _gaussian(z: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Mean ``(D,)`` and whitening ``L`` ``(D, D)`` (``L L^T`` the precision, so ``d^2 = |(z - m) L|^2``)
    of samples ``z`` ``(N, D)``, the covariance ridged by :data:`SHRINKAGE`."""
    cov = np.cov(z, rowvar=False)
    cov += SHRINKAGE * np.trace(cov) / len(cov) * np.eye(len(cov))
    return z.mean(axis=0), np.linalg.cholesky(np.linalg.inv(cov))


def _track_fold(samples: SplitSamples, indices: NDArray[np.int64]) -> NDArray[np.bool_]:
    """``(N,)`` which of two folds each sample's track falls in (all samples of a track in one)."""
    owners, rows = samples.current_rows(indices)
    tracks = np.empty(len(indices), np.int64)
    for position in np.unique(owners):
        own = owners == position
        tracks[own] = np.asarray(samples.recordings[position].arrays["track_id"])[rows[own]]
    return (tracks * 2_654_435_761 + owners * 40_503) % 1_000_003 % 2 == 1


def _out_of_fold_distances(z: NDArray[np.float64], fold: NDArray[np.bool_]) -> NDArray[np.float64]:
    """``(N,)`` squared Mahalanobis distance of each sample under the Gaussian fitted on the other fold.

    Samples of one track are strongly correlated, so a fit's own samples lie closer to its mean than
    new vehicles of the same traffic do; the support's percentile is taken on vehicles the fit did
    not see.
    """
    if fold.all() or not fold.any():  # a single track: nothing to hold out
        mean, whitening = _gaussian(z)
        return (((z - mean) @ whitening) ** 2).sum(axis=1)
    d2 = np.empty(len(z))
    for held_out in (fold, ~fold):
        mean, whitening = _gaussian(z[~held_out])
        d2[held_out] = (((z[held_out] - mean) @ whitening) ** 2).sum(axis=1)
    return d2


def fit_guard(model: POVL, train: SplitSamples, val: SplitSamples, seed: int = 0,
              samples: int = GUARD_SAMPLES) -> dict[str, Any]:
    """Fit ``model.guard`` in place and switch it on.

    Args:
        model: a trained model with its calibration.
        train, val: its training and validation splits.
        seed: seed of the sample subsets.
        samples: training (and at most as many validation) samples drawn.

    Returns:
        what was fitted, for the checkpoint's metadata.
    """
    if len(train) == 0 or len(val) == 0:
        raise PovlInputError("fitting the evidence guard needs train and val samples")
    guard = model.guard
    horizon, dt = model.config.horizon, model.config.step_s
    indices = train.draw(np.random.default_rng([seed, 11]), min(samples, len(train)))
    batch, _ = train.batch(indices)
    linear = LinearResidualPredictor(horizon, dt)
    linear.fit(batch)
    inputs = batch.observation[:, -1, list(LINEAR_COLUMNS)].astype(np.float64)
    low, high = np.percentile(inputs, INPUT_RANGE_PERCENTILES, axis=0)

    _, train_evidence = unguarded_outputs(model, batch)
    z = train_evidence.double().numpy()
    mean, whitening = _gaussian(z)
    threshold = float(np.percentile(_out_of_fold_distances(z, _track_fold(train, indices)), SUPPORT_PERCENTILE))
    shares = _lane_pair_shares(train)
    val_indices = np.sort(np.random.default_rng([seed, 12]).choice(len(val), min(samples, len(val)), replace=False))
    val_batch, _ = val.batch(val_indices)
    params, val_evidence = unguarded_outputs(model, val_batch)

    with torch.no_grad():
        guard.linear_weights.copy_(torch.from_numpy(linear.weights))
        guard.linear_sigma.copy_(torch.from_numpy(linear.sigma))
        guard.input_low.copy_(torch.from_numpy(low))
        guard.input_high.copy_(torch.from_numpy(high))
        guard.input_std.copy_(torch.from_numpy(np.maximum(inputs.std(axis=0), 1e-3)))
        guard.score_mean.copy_(torch.from_numpy(mean))
        guard.score_whitening.copy_(torch.from_numpy(whitening))
        guard.score_threshold.fill_(threshold)
        guard.lane_pairs_seen.copy_(torch.from_numpy((shares >= MIN_PAIR_SHARE).astype(np.float64)))
        guard.base_weight.fill_(0.0)
        guard.prior_shrink.fill_(1.0)
        guard.fitted.fill_(1.0)
    guard.refresh()

    obs = torch.from_numpy(val_batch.observation)
    with torch.inference_mode():
        outside = guard.weight(val_evidence, obs)  # w with w_0 = 0
        inside = outside == 0  # w_0 is the weight inside the support: fitted where the guard does not act
        linear_mean = guard.linear_mean(obs[inside])
        future = torch.from_numpy(val_batch.future)[inside]
        nll = {}
        for w0 in BASE_WEIGHTS:
            widened = widen(params[inside], linear_mean, guard.linear_sigma, torch.tensor(w0))
            nll[w0] = float(bivariate_nll(widened, future).mean())
    base = min(nll, key=nll.__getitem__) if bool(inside.any()) else 0.0
    guard.base_weight.fill_(base)
    return {
        "train_samples": len(batch.observation), "val_samples": len(val_indices), "seed": seed,
        "support_percentile": SUPPORT_PERCENTILE, "threshold_d2": threshold,
        "unseen_lane_pairs": [[int(p // N_LANE_TYPES), int(p % N_LANE_TYPES)]
                              for p in np.flatnonzero(shares < MIN_PAIR_SHARE)],
        "base_weight": base, "val_nll_by_base_weight": {f"{w:g}": v for w, v in nll.items()},
        "val_share_outside_support": float((outside > 0).double().mean()),
    }


def guard_checkpoint(checkpoint: str | os.PathLike[str], prepared_dir: str | os.PathLike[str],
                     out: str | os.PathLike[str], samples: int = GUARD_SAMPLES, seed: int = 0) -> dict[str, Any]:
    """Write ``checkpoint`` to ``out`` (atomically) with its evidence guard fitted on ``prepared_dir``'s
    train and val splits (the data the model was trained on); the weights do not change."""
    if Path(out).resolve() == Path(checkpoint).resolve():
        raise PovlInputError(f"{out}: write the guarded checkpoint to a new folder, not over {checkpoint}")
    model, meta = load_checkpoint(checkpoint)
    manifest, recordings = open_prepared(prepared_dir)
    require_matching_features(meta, manifest, prepared_dir)
    config = FeatureConfig.from_json(manifest["config"])
    train = SplitSamples([r for r in recordings if r.split == "train"], config)
    val = SplitSamples([r for r in recordings if r.split == "val"], config)
    if len(train) == 0 or len(val) == 0:
        raise PovlInputError(f"{prepared_dir}: fitting the evidence guard needs samples in both the train and the "
                             "val split")
    report = fit_guard(model, train, val, seed=seed, samples=samples)
    meta = {key: value for key, value in meta.items() if key not in ("feature_version", "model", "optimizer_layout")}
    meta["guard"] = {**report, "fitted_on": str(prepared_dir), "from": str(checkpoint)}
    save_checkpoint(Path(out), model, meta)
    return report
