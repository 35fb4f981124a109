"""What the planner is told about the other vehicles: their predicted 5-s futures in the planning frame.

Three sources, one interface: the recorded future (``GT``), and any :class:`~povl.models.Predictor`
run on the frames the EV has observed of each vehicle (``CV``, ``POVL``). Predictions come out as
main-frame positions ``(s, d)`` [m], converted from the frame of each vehicle's own path, with the
standard deviations of the prediction along and across its path (taken as the main frame's: the
paths' headings differ by a few degrees where they meet).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from povl.features.config import FeatureConfig
from povl.features.samples import Batch, observation_batch
from povl.models import KinematicPredictor, Predictor
from povl.plan.scenarios import RecordingScene


@dataclass
class Forecast:
    """Predicted futures of ``M`` vehicles.

    Attributes:
        positions: ``(M, horizon, 2)`` main-frame ``(s, d)`` [m].
        sigma: ``(M, horizon, 2)`` standard deviations [m] along and across (0: a perfect forecast).
    """

    positions: NDArray[np.float64]
    sigma: NDArray[np.float64]


class Forecaster(Protocol):
    """Predicted main-frame positions of vehicles at the next ``horizon`` steps."""

    name: str

    def forecast(self, scene: RecordingScene, rows: NDArray[np.int64], lengths: NDArray[np.int64]) -> Forecast:
        """Positions ``(s, d)`` [m] and their standard deviations of the vehicles at ``rows``.

        Args:
            rows: ``(M,)`` the vehicles' current rows.
            lengths: ``(M,)`` frames the EV has observed of each (1..15), the current one included.
        """
        ...


class GroundTruthForecaster:
    """The recorded future; past the end of a track, its last recorded velocity continues."""

    name = "GT"

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon

    def forecast(self, scene: RecordingScene, rows: NDArray[np.int64], lengths: NDArray[np.int64]) -> Forecast:
        segment = np.asarray(scene.arrays["segment"])
        n = len(segment)
        ahead = rows[:, None] + np.arange(1, self.horizon + 1)[None, :]
        inside = (ahead < n) & (segment[np.minimum(ahead, n - 1)] == segment[rows][:, None])
        available = np.cumprod(inside, axis=1).sum(axis=1)  # recorded steps ahead, contiguous
        k = np.arange(1, self.horizon + 1)[None, :]
        known = np.minimum(k, available[:, None])
        last = rows[:, None] + known
        beyond = (k - known) * scene.dt
        s = scene.s[last] + scene.vs[last] * beyond
        d = scene.d[last] + scene.vd[last] * beyond
        positions = np.stack([s, d], axis=2)
        return Forecast(positions, np.zeros_like(positions))


class ModelForecaster:
    """A :class:`Predictor` on the observed frames; vehicles observed once get constant velocity.

    Constant velocity needs only the current frame (its velocity features); a learned model needs
    at least ``min_length`` frames.
    """

    def __init__(self, predictor: Predictor, config: FeatureConfig, min_length: int = 2,
                 fallback: KinematicPredictor | None = None) -> None:
        self.name = predictor.name
        self.predictor = predictor
        self.config = config
        self.min_length = 1 if isinstance(predictor, KinematicPredictor) else min_length
        self.fallback = fallback or KinematicPredictor("cv", config.horizon, 1.0 / config.sample_rate_hz)

    def forecast(self, scene: RecordingScene, rows: NDArray[np.int64], lengths: NDArray[np.int64]) -> Forecast:
        out = np.empty((len(rows), self.config.horizon, 2))
        sigma = np.empty_like(out)
        short = lengths < self.min_length
        a = scene.arrays
        for predictor, pick in ((self.predictor, ~short), (self.fallback, short)):
            if pick.any():
                batch = observation_batch(a["features"], a["frenet"], a["path"], rows[pick], lengths[pick],
                                          self.config)
                prediction = predictor.predict(batch)
                out[pick] = self._to_main(scene, batch, prediction.mean)
                sigma[pick] = np.sqrt(np.diagonal(prediction.cov, axis1=-2, axis2=-1))
        return Forecast(out, sigma)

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
