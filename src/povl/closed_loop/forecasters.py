"""What the planner is told about the other vehicles: their predicted 5-s futures in the planning frame.

Three sources, one interface: the recorded future (``GT``, optionally with Gaussian noise for the
study's sensitivity check), and any :class:`~povl.models.Predictor` run on what the EV's online
scene has observed of each vehicle (``CV``, ``POVL``, the fixed-length transformer). Predictions come out as
main-frame positions ``(s, d)`` [m], converted from the frame of each vehicle's own path, with the
standard deviations of the prediction along and across its path (taken as the main frame's: the
paths' headings differ by a few degrees where they meet).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.margins import MarginTable, gaussian_quantile
from povl.closed_loop.perception import Perceived
from povl.closed_loop.scenarios import RecordingScene, Scenario
from povl.closed_loop.world import NO_ROW
from povl.errors import PovlInputError
from povl.features.config import N_FEATURES, FeatureConfig
from povl.features.samples import Batch
from povl.models import KinematicPredictor, Prediction, Predictor
from povl.plan.contingency import ModeForecast


@dataclass
class Forecast:
    """Predicted futures of ``M`` vehicles.

    Attributes:
        positions: ``(M, horizon, 2)`` main-frame ``(s, d)`` [m].
        sigma: ``(M, horizon, 2)`` standard deviations [m] along and across (0: a perfect forecast).
        margin: ``(M, horizon, 2)`` calibrated safety margins [m] (:mod:`povl.closed_loop.margins`), or
            ``None``: the planner scales ``sigma``.
        modes: a K-mode model's modes in the same frame (``positions`` and ``sigma`` are their
            moment-matched forecast), for the contingency planner; ``None``: one forecast.
    """

    positions: NDArray[np.float64]
    sigma: NDArray[np.float64]
    margin: NDArray[np.float64] | None = None
    modes: ModeForecast | None = None


class Forecaster(Protocol):
    """Predicted main-frame positions of vehicles at the next ``horizon`` steps."""

    name: str

    def begin(self, scenario: Scenario) -> None:
        """A new scenario starts (a forecaster whose errors are drawn per scenario draws them anew)."""
        ...

    def forecast(self, scene: RecordingScene, perceived: Perceived) -> Forecast:
        """Positions ``(s, d)`` [m] and their standard deviations of the perceived vehicles."""
        ...


class GroundTruthForecaster:
    """The recorded future; past the end of a track, its last recorded velocity continues."""

    name = "GT"

    def __init__(self, horizon: int, calibrated: bool = False) -> None:
        self.horizon = horizon
        self.calibrated = calibrated  # report margins (zero: the forecast is exact)

    def begin(self, scenario: Scenario) -> None:
        pass

    def forecast(self, scene: RecordingScene, perceived: Perceived) -> Forecast:
        if (perceived.rows == NO_ROW).any():
            raise PovlInputError("the ground-truth forecasters need the replay world: in a reactive world the "
                                 "others' recorded futures are not theirs any more")
        positions = recorded_future(scene, perceived.rows, self.horizon)
        return Forecast(positions, np.zeros_like(positions), np.zeros_like(positions) if self.calibrated else None)


def recorded_future(scene: RecordingScene, rows: NDArray[np.int64], horizon: int) -> NDArray[np.float64]:
    """``(M, horizon, 2)`` recorded main-frame positions [m] after ``rows``; past the end of a track its
    last recorded velocity continues."""
    segment = scene.segment
    n = len(segment)
    ahead = rows[:, None] + np.arange(1, horizon + 1)[None, :]
    inside = (ahead < n) & (segment[np.minimum(ahead, n - 1)] == segment[rows][:, None])
    available = np.cumprod(inside, axis=1).sum(axis=1)  # recorded steps ahead, contiguous
    k = np.arange(1, horizon + 1)[None, :]
    known = np.minimum(k, available[:, None])
    last = rows[:, None] + known
    beyond = (k - known) * scene.dt
    s = scene.s[last] + scene.vs[last] * beyond
    d = scene.d[last] + scene.vd[last] * beyond
    return np.stack([s, d], axis=2)


class NoisyGroundTruthForecaster(GroundTruthForecaster):
    """The recorded future displaced by Gaussian noise of ``sigma_m`` [m] per vehicle and axis, drawn
    anew at every planning step and the same over the horizon (a forecast that is off, not one that
    jitters from step to step of its own horizon), reported to the planner as its standard deviation;
    seeded by recording and step so that a rerun draws the same noise."""

    def __init__(self, horizon: int, sigma_m: float, seed: int = 0, calibrated: bool = False) -> None:
        super().__init__(horizon, calibrated)
        self.sigma_m = sigma_m
        self.seed = seed
        self.name = f"GT+{sigma_m:g}m"

    def forecast(self, scene: RecordingScene, perceived: Perceived) -> Forecast:
        exact = super().forecast(scene, perceived)
        rng = np.random.default_rng([self.seed, scene.recording_id, perceived.observations.step,
                                     round(self.sigma_m * 1000)])
        noise = rng.normal(0.0, self.sigma_m, (len(exact.positions), 1, 2))
        sigma = np.full_like(exact.positions, self.sigma_m)
        return Forecast(exact.positions + noise, sigma, gaussian_quantile() * sigma if self.calibrated else None)


class ModelForecaster:
    """A :class:`Predictor` on the observed frames; vehicles observed fewer than ``min_length`` steps
    get constant velocity.

    Constant velocity needs only the current frame (its velocity features); a learned model needs
    at least 2 frames, a fixed-length one its full ``max_observation`` (``min_length=15``: it is CV
    until then, as a fixed-length system would be).
    """

    def __init__(self, predictor: Predictor, config: FeatureConfig, min_length: int = 2,
                 fallback: KinematicPredictor | None = None, name: str | None = None,
                 margins: dict[str, MarginTable] | None = None, with_modes: bool = False) -> None:
        self.name = name or predictor.name
        self.with_modes = with_modes  # hand a K-mode predictor's modes to the planner (its contingencies)
        self.predictor = predictor
        self.config = config
        self.min_length = 1 if isinstance(predictor, KinematicPredictor) else min_length
        self.fallback = fallback or KinematicPredictor("cv", config.horizon, 1.0 / config.sample_rate_hz)
        self.margins = margins  # by predictor name; None: no calibrated margins
        if margins is not None and not {self.predictor.name, self.fallback.name} <= set(margins):
            raise PovlInputError(f"{self.name}: no calibrated margins for {self.predictor.name} and "
                                 f"{self.fallback.name} (the prepared data need a validation split)")

    def begin(self, scenario: Scenario) -> None:
        pass

    def warm_up(self) -> None:
        """Run the predictor once on a placeholder sample. A network's first forward sets up PyTorch's
        kernels (about half a second); done once in a process that then forks, no forked run's first
        step pays for it."""
        window = self.config.max_observation
        self.predictor.predict(Batch(observation=np.zeros((1, window, N_FEATURES), np.float32),
                                     padding_mask=np.zeros((1, window), np.bool_),
                                     observation_length=np.array([window]),
                                     future=np.zeros((1, self.config.horizon, 2), np.float32),
                                     origin=np.zeros((1, 2)), path=np.zeros(1, np.int8)))

    def forecast(self, scene: RecordingScene, perceived: Perceived) -> Forecast:
        out = np.empty((len(perceived.rows), self.config.horizon, 2))
        sigma = np.empty_like(out)
        margin = None if self.margins is None else np.empty_like(out)
        short = perceived.lengths < self.min_length
        modes: ModeForecast | None = None
        for predictor, pick in ((self.predictor, ~short), (self.fallback, short)):
            if pick.any():
                batch = perceived.batch(pick, self.config.horizon)
                prediction = predictor.predict(batch)
                out[pick] = self._to_main(scene, batch, prediction.mean)
                sigma[pick] = np.sqrt(np.diagonal(prediction.cov, axis1=-2, axis2=-1))
                if margin is not None and self.margins is not None:
                    margin[pick] = self.margins[predictor.name].margin(sigma[pick], perceived.lengths[pick])
                if self.with_modes and prediction.modes > 1:
                    modes = self._modes_of(scene, batch, prediction, pick, out, sigma)
        if modes is not None and short.any():  # a vehicle seen too briefly for the model: its CV forecast, one mode
            modes.positions[short] = out[short][:, None]
            modes.sigma[short] = sigma[short][:, None]
            modes.probability[short] = 0.0
            modes.probability[short, 0] = 1.0
        return Forecast(out, sigma, margin, modes)

    def _modes_of(self, scene: RecordingScene, batch: Batch, prediction: Prediction, pick: NDArray[np.bool_],
                  out: NDArray[np.float64], sigma: NDArray[np.float64]) -> ModeForecast:
        """The modes of ``prediction`` (for the rows ``pick`` of the ``M`` perceived vehicles) in the main
        frame; the other rows hold their forecast ``out``, ``sigma`` as one certain mode."""
        if prediction.mode_mean is None or prediction.mode_cov is None or prediction.mode_probability is None:
            raise ValueError("a unimodal prediction has no modes")
        m, k = len(out), prediction.modes
        positions = np.repeat(out[:, None], k, axis=1)
        spread = np.repeat(sigma[:, None], k, axis=1)
        probability = np.zeros((m, k))
        probability[:, 0] = 1.0
        for j in range(k):
            positions[pick, j] = self._to_main(scene, batch, prediction.mode_mean[:, j])
            spread[pick, j] = np.sqrt(np.diagonal(prediction.mode_cov[:, j], axis1=-2, axis2=-1))
        probability[pick] = prediction.mode_probability
        return ModeForecast(positions, spread, probability)

    @staticmethod
    def _to_main(scene: RecordingScene, batch: Batch, mean: NDArray[np.float64]) -> NDArray[np.float64]:
        """Displacements in each vehicle's path frame -> main-frame positions ``(M, H, 2)`` [m]."""
        s = batch.origin[:, None, 0] + mean[..., 0]
        d = batch.origin[:, None, 1] + mean[..., 1]
        for path_id in range(1, len(scene.road.paths)):
            rows = batch.path == path_id
            if rows.any():
                x, y = scene.road.path(path_id).to_cartesian(s[rows], d[rows])
                s[rows], d[rows] = scene.road.main_path.to_frenet(x, y)
        return np.stack([s, d], axis=2)
