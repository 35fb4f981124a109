"""Validation during training: Cartesian RMSE (the number a model is selected on) and the fitted
sigma calibration.

A model is selected on the validation split's **cumulative Cartesian RMSE to 5 s** (the
evaluation's headline definition), with 1 s reported beside it; the Frenet RMSE over all steps
and the NLL are logged too.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from povl.data import read_recording
from povl.features import Batch, road_of
from povl.features.split_samples import SplitSamples
from povl.models import POVL, bivariate_nll
from povl.models.predictor import Prediction, covariance
from povl.road import RoadModel

# a bivariate Gaussian holds 1 - exp(-k^2 / 2) of its mass inside its k-sigma ellipse
IDEAL_COVERAGE = (1.0 - math.exp(-0.5), 1.0 - math.exp(-2.0))  # 39.3 %, 86.5 %
FACTOR_GRID = np.exp(np.linspace(math.log(0.25), math.log(4.0), 61))  # candidate factors on sigma
# a floor must buy more than sampling noise: 2e-4 of squared coverage error per unit of floor
FLOOR_PENALTY = 2e-4
FLOOR_GRID = np.concatenate([[0.0], np.exp(np.linspace(math.log(0.005), math.log(1.0), 25))])  # x residual scale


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
    def build(cls, samples: SplitSamples, tracks_files: list[Path], indices: NDArray[np.int64]) -> ValidationSet:
        """Read the roads of every validation recording once."""
        return cls(samples, indices, [road_of(read_recording(path)) for path in tracks_files])


@dataclass
class Validation:
    """Validation metrics of a model (uncalibrated) and what its calibration is fitted on.

    Attributes:
        metrics: ``nll`` (nats per step), ``rmse_frenet`` (all steps, [m]), ``rmse_1s`` and
            ``rmse_5s`` (cumulative Cartesian [m], 5 s meaning the whole horizon).
        error, sigma, rho, scale: the inputs of :func:`fit_sigma_calibration`.
    """

    metrics: dict[str, float]
    error: NDArray[np.float64]
    sigma: NDArray[np.float64]
    rho: NDArray[np.float64]
    scale: NDArray[np.float64]

    def calibration(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The per-step ``(factor, floor)`` fitted on these samples."""
        return fit_sigma_calibration(self.error, self.sigma, self.rho, self.scale)


@contextmanager
def uncalibrated(model: POVL) -> Iterator[POVL]:
    """``model`` in eval and inference mode with the identity calibration and without its evidence
    guard (which acts after the calibration); its own are restored after."""
    model.eval()
    saved = model.sigma_calibration.clone(), model.sigma_floor.clone(), model.guard.active
    model.reset_calibration()
    model.guard.active = False
    try:
        with torch.inference_mode():
            yield model
    finally:
        model.sigma_calibration.copy_(saved[0])
        model.sigma_floor.copy_(saved[1])
        model.guard.active = saved[2]


def validate(model: POVL, val: ValidationSet, chunk: int = 4096) -> Validation:
    """Run ``model`` (without its calibration) on the validation samples."""
    nll_sum = frenet_sum = 0.0
    squared, errors, sigmas, rhos = [], [], [], []
    horizon = model.config.horizon
    with uncalibrated(model):
        for i in range(0, len(val.indices), chunk):
            indices = val.indices[i : i + chunk]
            batch, _ = val.samples.batch(indices)
            params = model(torch.from_numpy(batch.observation), torch.from_numpy(batch.padding_mask))
            future = torch.from_numpy(batch.future)
            nll_sum += float(bivariate_nll(params, future).sum())
            frenet_sum += float(((params[..., :2] - future) ** 2).sum())
            p = params.double().numpy()
            pred = Prediction(p[..., :2], covariance(p[..., 2:4], p[..., 4]))
            errors.append(batch.future - p[..., :2])
            sigmas.append(p[..., 2:4])
            rhos.append(p[..., 4])
            squared.append(_cartesian_squared_error(pred, batch, indices, val))
    se = np.concatenate(squared)
    count = se.size
    steps_1s = max(1, round(horizon / 5))
    metrics = {
        "nll": nll_sum / count,
        "rmse_frenet": math.sqrt(frenet_sum / count),
        "rmse_1s": float(np.sqrt(se[:, :steps_1s].mean())),
        "rmse_5s": float(np.sqrt(se.mean())),
    }
    return Validation(metrics, np.concatenate(errors), np.concatenate(sigmas), np.concatenate(rhos),
                      model.target_scale.double().numpy())


def fit_sigma_calibration(error: NDArray[np.float64], sigma: NDArray[np.float64], rho: NDArray[np.float64],
                          scale: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-step ``factor`` and ``floor`` ``(H,)`` of the covariance ``factor^2 C + diag((floor * scale)^2)``.

    Chosen on a grid, per step, so that the shares of truths inside the 1-sigma and 2-sigma
    ellipses come closest (least squares over both) to a Gaussian's 39.3 % and 86.5 %, a small
    penalty on the floor deciding between fits that sampling noise cannot tell apart. Prediction
    errors of traffic are heavier-tailed than a Gaussian (most samples very accurate, a few very
    badly wrong); a factor alone cannot match both shares, the floor widens the over-confident
    small ellipses most.

    Args:
        error: ``(N, H, 2)`` truth minus mean [m]; sigma: ``(N, H, 2)`` [m]; rho: ``(N, H)``;
        scale: ``(H, 2)`` [m] the model's residual scale.
    """
    return fit_worst_case_calibration([(error, sigma, rho)], scale)


def fit_worst_case_calibration(sets: list[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]],
                               scale: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`fit_sigma_calibration` over several sample sets: per step, the grid point whose worst
    set comes closest to 39.3 % / 86.5 % (one set: the same fit).

    Args:
        sets: ``(error, sigma, rho)`` of each set, shaped as in :func:`fit_sigma_calibration`.
        scale: ``(H, 2)`` [m] the model's residual scale.
    """
    horizon = sets[0][0].shape[1]
    factor, floor = np.ones(horizon), np.zeros(horizon)
    for k in range(horizon):
        loss = np.max([coverage_loss(e[:, k], s[:, k], r[:, k], scale[k]) for e, s, r in sets], axis=0)
        i, j = np.unravel_index(int(np.argmin(loss + FLOOR_PENALTY * FLOOR_GRID[None, :])), loss.shape)
        factor[k], floor[k] = FACTOR_GRID[i], FLOOR_GRID[j]
    return factor, floor


def coverage_loss(error: NDArray[np.float64], sigma: NDArray[np.float64], rho: NDArray[np.float64],
                  scale: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(factors, floors)`` squared distance of the 1-sigma and 2-sigma ellipse shares from a
    Gaussian's, for every point of ``FACTOR_GRID`` x ``FLOOR_GRID``, at one horizon step.

    Args:
        error: ``(N, 2)`` truth minus mean [m]; sigma: ``(N, 2)`` [m]; rho: ``(N,)``;
        scale: ``(2,)`` [m] the model's residual scale at this step.
    """
    c2 = FACTOR_GRID[:, None, None] ** 2
    f2 = FLOOR_GRID[None, :, None] ** 2
    var_s = c2 * sigma[:, 0] ** 2 + f2 * scale[0] ** 2  # (factors, floors, N)
    var_d = c2 * sigma[:, 1] ** 2 + f2 * scale[1] ** 2
    cov = c2 * rho * sigma[:, 0] * sigma[:, 1]
    det = np.maximum(var_s * var_d - cov**2, 1e-18)
    m2 = (var_d * error[:, 0] ** 2 - 2 * cov * error[:, 0] * error[:, 1] + var_s * error[:, 1] ** 2) / det
    inside = [np.mean(m2 <= radius**2, axis=-1) for radius in (1.0, 2.0)]
    return (inside[0] - IDEAL_COVERAGE[0]) ** 2 + (inside[1] - IDEAL_COVERAGE[1]) ** 2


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
