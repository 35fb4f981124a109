"""The study's set of forecasters: GT (exact, with noise, or with a forecaster's matched error), CV,
POVL and the fixed-length transformer, and what they are calibrated with (CV's error scale on the
train split; margins and error profiles on the validation split, fitted once by the study)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.forecasters import (
    Forecaster,
    GroundTruthForecaster,
    ModelForecaster,
    NoisyGroundTruthForecaster,
)
from povl.closed_loop.margins import MarginTable
from povl.closed_loop.matched_noise import MatchedNoiseForecaster
from povl.features.config import FeatureConfig
from povl.models import KinematicPredictor, Predictor

MODES_NAME = "POVL-K"  # a K-mode model's moment-matched forecast (the single-plan planner)
CONTINGENCY_NAME = "POVL-KC"  # the same model's modes for the contingency planner


def cv_error_scale(recordings: Sequence[Any], config: FeatureConfig, seed: int = 0) -> NDArray[np.float64] | None:
    """``(H, 2)`` constant velocity's per-step error scale [m] on the train split (``None`` without one)."""
    from povl.eval.evaluate import calibration_batch

    calib = calibration_batch(list(recordings), config, seed)
    if calib is None:
        return None
    cv = KinematicPredictor("cv", config.horizon, 1.0 / config.sample_rate_hz)
    cv.calibrate(calib)
    return cv.sigma


def make_forecasters(checkpoint: Path | None, config: FeatureConfig, cv_sigma: NDArray[np.float64] | None = None,
                     fixed_checkpoint: Path | None = None, noise_levels: Sequence[float] = (),
                     ground_truth: bool = True, margins: dict[str, MarginTable] | None = None,
                     matched: dict[str, NDArray[np.float64]] | None = None,
                     modes_checkpoint: Path | None = None) -> list[Forecaster]:
    """GT, GT with Gaussian noise of each of ``noise_levels`` [m] (only with ``ground_truth``: a reactive
    world has none), CV (with the per-step error scale ``cv_sigma``, :func:`cv_error_scale`; unit
    without), POVL given a checkpoint, and the fixed-length transformer given ``fixed_checkpoint``
    (``FL``: CV until a vehicle has been observed for 15 steps). Vehicles observed once get CV.

    With ``matched`` (error profiles ``(H, 2)`` by forecaster name, in the order given) GT displaced by
    each forecaster's error, ``GT~<name>`` (:mod:`povl.closed_loop.matched_noise`). With ``margins``
    (:func:`forecast_predictors`' tables by name, :mod:`povl.closed_loop.margins`) every forecast
    carries calibrated margins: GT's are 0, the noisy GTs' their noise's Gaussian quantile.

    With ``modes_checkpoint`` (a K-mode model) two more: ``POVL-K``, its moment-matched forecast for
    the single-plan planner, and ``POVL-KC``, the same with its modes for the contingency planner
    (:mod:`povl.plan.contingency`), so that the model's and the planner's shares can be told apart.
    """
    calibrated = margins is not None
    cv, predictors = forecast_predictors(checkpoint, config, cv_sigma, fixed_checkpoint, modes_checkpoint)
    out: list[Forecaster] = [GroundTruthForecaster(config.horizon, calibrated)] if ground_truth else []
    out += [NoisyGroundTruthForecaster(config.horizon, level, calibrated=calibrated)
            for level in noise_levels] if ground_truth else []
    out += [MatchedNoiseForecaster(config.horizon, like, profile, calibrated=calibrated)
            for like, profile in (matched or {}).items()] if ground_truth else []
    for predictor in predictors:
        if predictor.name == MODES_NAME:
            out.append(ModelForecaster(predictor, config, fallback=cv, margins=margins))
            out.append(ModelForecaster(predictor, config, fallback=cv, margins=margins, name=CONTINGENCY_NAME,
                                       with_modes=True))
            continue
        min_length = config.max_observation if predictor.name == "FL" else 2
        out.append(ModelForecaster(predictor, config, min_length=min_length, fallback=cv, margins=margins))
    return out


def forecast_predictors(checkpoint: Path | None, config: FeatureConfig, cv_sigma: NDArray[np.float64] | None = None,
                        fixed_checkpoint: Path | None = None, modes_checkpoint: Path | None = None
                        ) -> tuple[KinematicPredictor, list[Predictor]]:
    """CV (with the per-step error scale ``cv_sigma``) and the predictors the model forecasters run:
    CV, POVL given ``checkpoint``, FL given ``fixed_checkpoint``, the K-mode model given
    ``modes_checkpoint`` (``POVL-K``)."""
    from povl.models import NeuralPredictor, load_checkpoint

    cv = KinematicPredictor("cv", config.horizon, 1.0 / config.sample_rate_hz, sigma=cv_sigma)
    predictors: list[Predictor] = [cv]
    for folder, name in ((checkpoint, "POVL"), (fixed_checkpoint, "FL"), (modes_checkpoint, MODES_NAME)):
        if folder is not None:
            model, _ = load_checkpoint(folder)
            predictors.append(NeuralPredictor(model, name=name))
    return cv, predictors
