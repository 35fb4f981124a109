"""Refit a trained checkpoint's sigma calibration on other validation recordings.

Training fits the per-step factor and floor on its own validation split. How wide the errors of a
model are depends on the data, above all on how exact the tracks are: the committed checkpoint's
ellipses are too wide on exact simulated tracks and about right on noisy ones. A user with
recordings of their own (their tracker, their site) refits the calibration on the val split of
those recordings, prepared with ``povl prepare``; the weights do not change. With several prepared
folders the fit is the worst case over them
(:func:`povl.train.validation.fit_worst_case_calibration`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from povl.errors import PovlInputError
from povl.eval.metrics import squared_mahalanobis
from povl.features import FeatureConfig, open_prepared
from povl.features.split_samples import SplitSamples
from povl.models import POVL, load_checkpoint, save_checkpoint
from povl.models.checkpoint import require_matching_features
from povl.models.povl import calibrate
from povl.models.predictor import covariance
from povl.train.validation import IDEAL_COVERAGE, fit_worst_case_calibration, uncalibrated

Outputs = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]
CHUNK = 4096


def uncalibrated_outputs(model: POVL, folder: str | os.PathLike[str], split: str, samples: int, seed: int,
                         meta: dict[str, Any] | None = None) -> tuple[Outputs, list[int]]:
    """The model's Frenet error, sigma and rho without its calibration on a seeded subset of ``split``.

    Returns:
        error ``(N, H, 2)`` truth minus mean [m], sigma ``(N, H, 2)`` [m], rho ``(N, H)``; and the
        ids of the split's recordings.

    Raises:
        PovlInputError: a folder with no samples in ``split``, or features other than ``meta``'s.
    """
    manifest, recordings = open_prepared(folder)
    if meta is not None:
        require_matching_features(meta, manifest, folder)
    chosen = [r for r in recordings if r.split == split]
    split_samples = SplitSamples(chosen, FeatureConfig.from_json(manifest["config"]))
    if len(split_samples) == 0:
        raise PovlInputError(f"{folder}: no {split} samples to calibrate on")
    indices = np.sort(np.random.default_rng(seed).choice(len(split_samples), min(samples, len(split_samples)),
                                                         replace=False))
    parts = []
    with uncalibrated(model):
        for i in range(0, len(indices), CHUNK):
            batch, _ = split_samples.batch(indices[i : i + CHUNK])
            p = model(torch.from_numpy(batch.observation), torch.from_numpy(batch.padding_mask)).double().numpy()
            parts.append((batch.future - p[..., :2], p[..., 2:4], p[..., 4]))
    error, sigma, rho = (np.concatenate([part[j] for part in parts]) for j in range(3))
    return (error, sigma, rho), sorted(int(r.recording_id) for r in chosen)


def calibrated_covariance(outputs: Outputs, factor: NDArray[np.float64], floor: NDArray[np.float64],
                          scale: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(N, H, 2, 2)`` covariance [m^2] of uncalibrated ``outputs`` under the calibration
    ``(factor, floor)`` ``(H,)`` (floor in units of the residual scale ``(H, 2)`` [m])."""
    _, sigma, rho = outputs
    s, r = calibrate(torch.from_numpy(sigma), torch.from_numpy(rho[..., None]), torch.from_numpy(factor[:, None]),
                     torch.from_numpy(floor[:, None] * scale))
    return covariance(s.numpy(), r.numpy()[..., 0])


def ellipse_shares(outputs: Outputs, factor: NDArray[np.float64], floor: NDArray[np.float64],
                   scale: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(H,)`` shares of truths inside the 1-sigma and 2-sigma ellipses under a calibration
    (as in :func:`calibrated_covariance`)."""
    error = outputs[0]
    m2 = squared_mahalanobis(np.zeros_like(error), calibrated_covariance(outputs, factor, floor, scale), error)
    return np.mean(m2 <= 1.0, axis=0), np.mean(m2 <= 4.0, axis=0)


def recalibrate(checkpoint: str | os.PathLike[str], prepared_dirs: list[Path], out: str | os.PathLike[str],
                samples: int = 20_000, seed: int = 0) -> dict[str, Any]:
    """Write ``checkpoint`` to ``out`` (atomically) with its calibration refitted on the val splits.

    Returns:
        per folder, the 1-sigma / 2-sigma shares ``(H,)`` before and after, and the new factor and floor.
    """
    if Path(out).resolve() == Path(checkpoint).resolve():
        raise PovlInputError(f"{out}: write the recalibrated checkpoint to a new folder, not over {checkpoint}")
    model, meta = load_checkpoint(checkpoint)
    scale = model.target_scale.double().numpy()
    before = model.sigma_calibration.double().numpy().copy(), model.sigma_floor.double().numpy().copy()
    sets, fitted_on = [], []
    for folder in prepared_dirs:
        outputs, recording_ids = uncalibrated_outputs(model, folder, "val", samples, seed, meta)
        sets.append(outputs)
        fitted_on.append({"folder": str(folder), "samples": len(outputs[0]), "recordings": recording_ids})
    factor, floor = fit_worst_case_calibration(sets, scale)
    report: dict[str, Any] = {"factor": factor.tolist(), "floor": floor.tolist(), "ideal": list(IDEAL_COVERAGE),
                              "folders": {}}
    for entry, outputs in zip(fitted_on, sets, strict=True):
        old, new = ellipse_shares(outputs, *before, scale), ellipse_shares(outputs, factor, floor, scale)
        report["folders"][entry["folder"]] = {
            "samples": entry["samples"],
            "before": {"within_1sigma": old[0].tolist(), "within_2sigma": old[1].tolist()},
            "after": {"within_1sigma": new[0].tolist(), "within_2sigma": new[1].tolist()}}
    model.sigma_calibration.copy_(torch.from_numpy(factor))
    model.sigma_floor.copy_(torch.from_numpy(floor))
    meta = {key: value for key, value in meta.items() if key not in ("feature_version", "model", "optimizer_layout")}
    meta["recalibration"] = {"from": str(checkpoint), "seed": seed, "fitted_on": fitted_on,
                             "sigma_calibration": factor.tolist(), "sigma_floor": floor.tolist()}
    save_checkpoint(Path(out), model, meta)
    return report
