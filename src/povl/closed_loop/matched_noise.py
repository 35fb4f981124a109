"""Forecasts of known quality for the study's self-check: the truth, displaced as a real forecaster errs.

The study can only be trusted to tell forecasters apart if it ranks forecasts whose quality is known
by construction. ``GT~POVL`` and ``GT~CV`` are the recorded future displaced by an error with the
**error profile** of POVL and of CV: per horizon step and axis (along and across the path), the RMS
of that forecaster's error on the validation split. The displacement of one vehicle is
``z * profile`` with ``z`` ``(2,)`` standard normal, drawn **once per vehicle and scenario** and kept
over the horizon and over the scenario's steps: a forecast that is consistently off for that
vehicle, growing with the horizon as the forecaster's error does, not one that jitters. The
planner is told the profile as its σ (the error is Gaussian with that spread, so σ is honest).

If the closed-loop measures do not rank GT < GT~POVL < GT~CV when POVL's error profile lies below
CV's, they cannot be expected to rank POVL and CV either (:func:`povl.study.comparisons.self_check_table`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.forecasters import Forecast, GroundTruthForecaster
from povl.closed_loop.margins import VALIDATION_SAMPLES, gaussian_quantile
from povl.closed_loop.perception import Perceived
from povl.closed_loop.scenarios import RecordingScene, Scenario
from povl.features.split_samples import SplitSamples
from povl.models import Predictor


def error_profile(predictor: Predictor, samples: SplitSamples, max_samples: int = VALIDATION_SAMPLES,
                  seed: int = 0) -> NDArray[np.float64] | None:
    """``(H, 2)`` RMS error [m] of ``predictor`` per horizon step along and across the path, on up to
    ``max_samples`` seeded samples of ``samples`` (``None`` when there are none)."""
    if len(samples) == 0:
        return None
    batch, _ = samples.batch(samples.draw(np.random.default_rng([seed, 37]), min(max_samples, len(samples))))
    error = batch.future.astype(np.float64) - predictor.predict(batch).mean
    return np.sqrt((error**2).mean(axis=0))


class MatchedNoiseForecaster(GroundTruthForecaster):
    """The recorded future displaced by ``z * profile``, ``z`` drawn once per vehicle and scenario."""

    def __init__(self, horizon: int, like: str, profile: NDArray[np.float64], seed: int = 0,
                 calibrated: bool = False) -> None:
        super().__init__(horizon, calibrated)
        self.name = f"GT~{like}"
        self.profile = np.asarray(profile, np.float64)
        self.seed = seed
        self._scenario: tuple[int, int, int] = (0, 0, 0)

    def begin(self, scenario: Scenario) -> None:
        self._scenario = (scenario.recording_id, scenario.road_key, scenario.start_step)

    def forecast(self, scene: RecordingScene, perceived: Perceived) -> Forecast:
        exact = super().forecast(scene, perceived)
        ids = perceived.vehicles.track_id
        z = np.array([np.random.default_rng([self.seed, *self._scenario, int(i)]).standard_normal(2) for i in ids])
        z = z.reshape(len(ids), 1, 2)
        sigma = np.broadcast_to(self.profile, exact.positions.shape).copy()
        return Forecast(exact.positions + z * self.profile[None], sigma,
                        gaussian_quantile() * sigma if self.calibrated else None)
