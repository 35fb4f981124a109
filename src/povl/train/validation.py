"""Validation during training: Cartesian RMSE (the number a model is selected on) and the fitted
sigma calibration.

A model is selected on the validation split's **cumulative Cartesian RMSE to 5 s** (the
evaluation's headline definition), with 1 s reported beside it; the Frenet RMSE over all steps
and the NLL are logged too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from povl.data import read_recording
from povl.eval.metrics import squared_mahalanobis
from povl.features import Batch, road_of
from povl.models import POVL, bivariate_nll
from povl.models.predictor import Prediction, covariance
from povl.road import RoadModel
from povl.train.data import SplitSamples

# a bivariate Gaussian holds 1 - exp(-k^2 / 2) of its mass inside its k-sigma ellipse
IDEAL_COVERAGE = (1.0 - math.exp(-0.5), 1.0 - math.exp(-2.0))  # 39.3 %, 86.5 %
CALIBRATION_GRID = np.exp(np.linspace(math.log(0.25), math.log(4.0), 241))  # candidate sigma factors


@dataclass
class ValidationSet:
    """A fixed, seeded subset of the validation split with each recording's roads.

    Attributes:
        samples: the validation split.
        indices: ``(V,)`` sorted global sample indices used.
        roads: per recording of ``samples`` (same order), its road models by road key.
    """

    samples: SplitSamples
    indices: NDArray[np.int64]
    roads: list[dict[int, RoadModel]]

    @classmethod
    def build(cls, samples: SplitSamples, tracks_files: list[str], indices: NDArray[np.int64]) -> ValidationSet:
        """Read the roads of every validation recording once."""
        return cls(samples, indices, [road_of(read_recording(path)) for path in tracks_files])


def validate(model: POVL, val: ValidationSet, chunk: int = 4096) -> dict[str, Any]:
    """Validation metrics of ``model`` (uncalibrated sigma) and the per-step sigma factor that
    would calibrate it.

    Returns ``nll`` (nats per step), ``rmse_frenet`` (all steps, [m]), ``rmse_1s`` and ``rmse_5s``
    (cumulative Cartesian [m], 5 s meaning the whole horizon) and ``sigma_calibration``
    ``(H,)`` from :func:`fit_sigma_calibration`.
    """
    model.eval()
    saved = model.sigma_calibration.clone()
    model.sigma_calibration.fill_(1.0)
    nll_sum = frenet_sum = 0.0
    squared, mahalanobis = [], []
    horizon = model.config.horizon
    try:
        with torch.inference_mode():
            for i in range(0, len(val.indices), chunk):
                indices = val.indices[i : i + chunk]
                batch, _ = val.samples.batch(indices)
                params = model(torch.from_numpy(batch.observation), torch.from_numpy(batch.padding_mask))
                future = torch.from_numpy(batch.future)
                nll_sum += float(bivariate_nll(params, future).sum())
                frenet_sum += float(((params[..., :2] - future) ** 2).sum())
                p = params.double().numpy()
                pred = Prediction(p[..., :2], covariance(p[..., 2:4], p[..., 4]))
                mahalanobis.append(squared_mahalanobis(pred.mean, pred.cov, batch.future))
                squared.append(_cartesian_squared_error(pred, batch, indices, val))
    finally:
        model.sigma_calibration.copy_(saved)
    se = np.concatenate(squared)
    m2 = np.concatenate(mahalanobis)
    count = se.size
    steps_1s = max(1, round(horizon / 5))
    return {
        "nll": nll_sum / count,
        "rmse_frenet": math.sqrt(frenet_sum / count),
        "rmse_1s": float(np.sqrt(se[:, :steps_1s].mean())),
        "rmse_5s": float(np.sqrt(se.mean())),
        "sigma_calibration": fit_sigma_calibration(m2).tolist(),
    }


def fit_sigma_calibration(mahalanobis_sq: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per-step factor ``(H,)`` on sigma that brings the shares of truths inside the 1-sigma and
    2-sigma ellipses closest (least squares over both) to a Gaussian's 39.3 % and 86.5 %.

    Errors of real traffic are heavier-tailed than a Gaussian, so one factor cannot match both;
    this one balances them. ``mahalanobis_sq`` is ``(N, H)`` at factor 1.
    """
    ordered = np.sort(mahalanobis_sq, axis=0)
    n = len(ordered)
    factors = np.empty(ordered.shape[1])
    for k in range(ordered.shape[1]):
        inside = [np.searchsorted(ordered[:, k], CALIBRATION_GRID**2 * radius**2, side="right") / n
                  for radius in (1.0, 2.0)]
        loss = (inside[0] - IDEAL_COVERAGE[0]) ** 2 + (inside[1] - IDEAL_COVERAGE[1]) ** 2
        factors[k] = CALIBRATION_GRID[int(np.argmin(loss))]
    return factors


def _cartesian_squared_error(pred: Prediction, batch: Batch, indices: NDArray[np.int64], val: ValidationSet
                             ) -> NDArray[np.float64]:
    """``(B, H)`` squared Cartesian error [m^2] of the samples ``indices`` against the recorded centres."""
    out = np.empty(pred.mean.shape[:2])
    steps = np.arange(1, pred.mean.shape[1] + 1)
    owners, rows = val.samples.current_rows(indices)
    for position in np.unique(owners):
        sel = owners == position
        arrays = val.samples.recordings[position].arrays
        sub = Batch(**{name: getattr(batch, name)[sel] for name in vars(batch)})
        xy, _ = Prediction(pred.mean[sel], pred.cov[sel]).cartesian(
            sub, np.asarray(arrays["direction"])[rows[sel]], val.roads[position])
        truth = np.asarray(arrays["xy"])[rows[sel][:, None] + steps[None, :]]
        out[sel] = ((xy - truth) ** 2).sum(-1)
    return out
