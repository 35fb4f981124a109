"""One interface for every predictor: a batch of observations in, Gaussian futures out."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
import torch
from numpy.typing import NDArray

from povl.features.samples import Batch
from povl.models.baselines import constant_acceleration, constant_velocity
from povl.models.guard import LINEAR_COLUMNS
from povl.models.povl import POVL
from povl.road import RoadModel


@dataclass
class Prediction:
    """Predicted futures of a batch, in the frame of each target's path at its current step.

    Attributes:
        mean: ``(B, H, 2)`` displacement ``(ds, dd)`` [m] from the current position.
        cov: ``(B, H, 2, 2)`` covariance [m^2] of that displacement.
        modes: a K-mode model's modes (``None`` for a unimodal predictor): ``mode_mean`` ``(B, K, H, 2)``
            [m], ``mode_cov`` ``(B, K, H, 2, 2)`` [m^2] as ``mean`` and ``cov``, ``mode_probability``
            ``(B, K)`` summing to 1; ``mean`` and ``cov`` are then their mixture's moment-matched
            Gaussian (after the evidence guard, which the modes are not given).
    """

    mean: NDArray[np.float64]
    cov: NDArray[np.float64]
    mode_mean: NDArray[np.float64] | None = None
    mode_cov: NDArray[np.float64] | None = None
    mode_probability: NDArray[np.float64] | None = None

    @property
    def modes(self) -> int:
        """K: the number of modes (1 for a unimodal forecast)."""
        return 1 if self.mode_probability is None else self.mode_probability.shape[1]

    def cartesian(
        self, batch: Batch, direction: NDArray[np.int64], roads: dict[int, RoadModel]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Cartesian positions ``(B, H, 2)`` [m] and covariances ``(B, H, 2, 2)`` [m^2].

        Sample ``i`` is on ``roads[direction[i]]`` in the frame of its path ``batch.path[i]``; the
        covariance is rotated by the path's heading at the predicted position.
        """
        return _cartesian(self.mean, self.cov, batch.origin, batch.path, np.asarray(direction), roads)

    def mode_cartesian(
        self, batch: Batch, direction: NDArray[np.int64], roads: dict[int, RoadModel]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The modes' Cartesian positions ``(B, K, H, 2)`` [m] and covariances ``(B, K, H, 2, 2)`` [m^2]
        (as :meth:`cartesian`); requires a K-mode prediction."""
        if self.mode_mean is None or self.mode_cov is None:
            raise ValueError("a unimodal prediction has no modes")
        k = self.modes
        xy, cov = _cartesian(self.mode_mean.reshape(-1, *self.mode_mean.shape[2:]),
                             self.mode_cov.reshape(-1, *self.mode_cov.shape[2:]), np.repeat(batch.origin, k, axis=0),
                             np.repeat(batch.path, k), np.repeat(np.asarray(direction), k), roads)
        return xy.reshape(self.mode_mean.shape), cov.reshape(self.mode_cov.shape)


def _cartesian(mean: NDArray[np.float64], cov: NDArray[np.float64], origin: NDArray[np.float64],
               path_id: NDArray[np.int64], direction: NDArray[np.int64], roads: dict[int, RoadModel]
               ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Positions ``(B, H, 2)`` [m] and covariances ``(B, H, 2, 2)`` [m^2] of the Frenet displacements
    ``mean`` ``(B, H, 2)`` and ``cov`` ``(B, H, 2, 2)`` from ``origin`` ``(B, 2)`` on path ``path_id`` ``(B,)``
    of road ``roads[direction]`` ``(B,)``."""
    xy = np.empty(mean.shape, dtype=np.float64)
    heading = np.zeros(mean.shape[:-1])
    s = origin[:, None, 0] + mean[..., 0]
    d = origin[:, None, 1] + mean[..., 1]
    for key, road in roads.items():
        for index in range(len(road.paths)):
            rows = (direction == key) & (path_id == index)
            if rows.any():
                path = road.path(index)
                xy[rows, :, 0], xy[rows, :, 1] = path.to_cartesian(s[rows], d[rows])
                heading[rows] = path.heading_at(s[rows])
    c, sn = np.cos(heading), np.sin(heading)
    rot = np.stack([np.stack([c, -sn], -1), np.stack([sn, c], -1)], -2)
    return xy, rot @ cov @ np.swapaxes(rot, -1, -2)


class Predictor(Protocol):
    """What evaluation and planning call."""

    name: str

    def predict(self, batch: Batch) -> Prediction:
        """Predict the futures of every target vehicle in ``batch``."""
        ...


def covariance(sigma: NDArray[np.float64], rho: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(..., 2, 2)`` covariance [m^2] from standard deviations ``(..., 2)`` [m] and correlation ``(...)``."""
    cov = np.empty((*sigma.shape[:-1], 2, 2))
    cov[..., 0, 0] = sigma[..., 0] ** 2
    cov[..., 1, 1] = sigma[..., 1] ** 2
    cov[..., 0, 1] = cov[..., 1, 0] = rho * sigma[..., 0] * sigma[..., 1]
    return cov


def gaussian_params(mean: NDArray[np.float64], cov: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(..., 5)`` (mu_s, mu_d, sigma_s, sigma_d, rho) of means ``(..., 2)`` and covariances ``(..., 2, 2)``;
    the inverse of :func:`covariance`."""
    sigma = np.sqrt(np.stack([cov[..., 0, 0], cov[..., 1, 1]], axis=-1))
    rho = cov[..., 0, 1] / (sigma[..., 0] * sigma[..., 1])
    return np.concatenate([mean, sigma, rho[..., None]], axis=-1)


class KinematicPredictor:
    """Constant velocity (``cv``) or constant acceleration (``ca``) with a per-step error scale.

    ``sigma`` ``(H, 2)`` [m] is the root-mean-square error of the baseline per step and axis on
    training data (see :func:`calibrate`), so that its NLL is a fair number.
    """

    def __init__(self, kind: str, horizon: int, dt: float, sigma: NDArray[np.float64] | None = None) -> None:
        self.name = {"cv": "CV", "ca": "CA"}[kind]
        self._fn = constant_velocity if kind == "cv" else constant_acceleration
        self.horizon, self.dt = horizon, dt
        self.sigma = np.ones((horizon, 2)) if sigma is None else np.asarray(sigma, np.float64)

    def displacement(self, batch: Batch) -> NDArray[np.float64]:
        """``(B, H, 2)`` predicted displacements [m]."""
        return self._fn(batch.observation, self.horizon, self.dt)

    def calibrate(self, batch: Batch) -> None:
        """Set the per-step error scale from a batch with known futures."""
        err = self.displacement(batch) - batch.future
        self.sigma = np.maximum(np.sqrt(np.mean(err**2, axis=0)), 1e-3)

    def predict(self, batch: Batch) -> Prediction:
        mean = self.displacement(batch)
        sigma = np.broadcast_to(self.sigma, mean.shape)
        return Prediction(mean, covariance(sigma, np.zeros(mean.shape[:-1])))


class LinearResidualPredictor:
    """Least squares of the residual over constant velocity on the last step's kinematics (``LS``).

    ``mean = CV + [1, x] W`` with ``x`` the last observed step's :data:`povl.models.guard.LINEAR_INPUTS` (position in
    the lane, velocities, accelerations, lane width, neighbouring lane types) and ``W`` ``(9, H * 2)``
    a ridge least-squares fit on training samples; the per-step error scale is the fit's residual
    RMS. A simple baseline that a learned model has to beat to show what it learns beyond
    kinematics.
    """

    def __init__(self, horizon: int, dt: float, ridge: float = 1e-3) -> None:
        self.name = "LS"
        self.horizon, self.dt, self.ridge = horizon, dt, ridge
        self._columns = list(LINEAR_COLUMNS)
        self.weights = np.zeros((len(self._columns) + 1, horizon * 2))
        self.sigma = np.ones((horizon, 2))

    def _design(self, batch: Batch) -> NDArray[np.float64]:
        last = batch.observation[:, -1, self._columns].astype(np.float64)
        return np.concatenate([np.ones((len(last), 1)), last], axis=1)

    def fit(self, batch: Batch) -> None:
        """Fit ``W`` and the error scale on a batch with known futures."""
        x = self._design(batch)
        residual = (batch.future - constant_velocity(batch.observation, self.horizon, self.dt)).reshape(len(x), -1)
        scale = np.maximum(x.std(axis=0), 1e-6)
        scale[0] = 1.0
        xs = x / scale
        gram = xs.T @ xs + self.ridge * len(x) * np.diag(np.r_[0.0, np.ones(x.shape[1] - 1)])
        self.weights = np.linalg.solve(gram, xs.T @ residual) / scale[:, None]
        err = (residual - x @ self.weights).reshape(len(x), self.horizon, 2)
        self.sigma = np.maximum(np.sqrt(np.mean(err**2, axis=0)), 1e-3)

    def predict(self, batch: Batch) -> Prediction:
        cv = constant_velocity(batch.observation, self.horizon, self.dt)
        mean = cv + (self._design(batch) @ self.weights).reshape(cv.shape)
        return Prediction(mean, covariance(np.broadcast_to(self.sigma, mean.shape), np.zeros(mean.shape[:-1])))


class NeuralPredictor:
    """A trained :class:`POVL` network behind the :class:`Predictor` interface (inference mode)."""

    def __init__(self, model: POVL, name: str = "POVL", device: str = "cpu", batch_size: int = 8192) -> None:
        self.name = name
        self.model = model.to(device).eval()
        self.device = device
        self.batch_size = batch_size

    @torch.inference_mode()
    def predict(self, batch: Batch) -> Prediction:
        """The forecast; a K-mode model's prediction also carries its modes (:class:`Prediction`)."""
        config = self.model.config
        outs, modes, log_probs = [], [], []
        for i in range(0, len(batch.observation), self.batch_size):
            obs = torch.from_numpy(np.ascontiguousarray(batch.observation[i : i + self.batch_size])).to(self.device)
            mask = torch.from_numpy(np.ascontiguousarray(batch.padding_mask[i : i + self.batch_size])).to(self.device)
            if config.modes == 1:
                outs.append(self.model(obs, mask).double().cpu().numpy())
                continue
            params, mode_params, log_prob = self.model.forecast_and_modes(obs, mask)
            outs.append(params.double().cpu().numpy())
            modes.append(mode_params.double().cpu().numpy())
            log_probs.append(log_prob.double().cpu().numpy())
        params = np.concatenate(outs) if outs else np.zeros((0, config.horizon, 5))
        prediction = Prediction(params[..., :2], covariance(params[..., 2:4], params[..., 4]))
        if config.modes == 1:
            return prediction
        mode_params = np.concatenate(modes) if modes else np.zeros((0, config.modes, config.horizon, 5))
        log_prob = np.concatenate(log_probs) if log_probs else np.zeros((0, config.modes))
        return replace(prediction, mode_mean=mode_params[..., :2],
                       mode_cov=covariance(mode_params[..., 2:4], mode_params[..., 4]),
                       mode_probability=np.exp(log_prob))


class EnsemblePredictor:
    """A deep ensemble: the equal-weight mixture of its members' Gaussians, moment-matched.

    The mean is the members' mean; the covariance is the mixture's,
    ``mean_i(C_i + mu_i mu_i^T) - mu mu^T``: the members' average covariance plus their spread
    about each other. It costs the sum of its members' inference.
    """

    def __init__(self, members: list[Predictor], name: str = "ensemble") -> None:
        if len(members) < 2:
            raise ValueError("an ensemble needs at least two members")
        self.members = members
        self.name = name

    def predict(self, batch: Batch) -> Prediction:
        predictions = [member.predict(batch) for member in self.members]
        means = np.stack([p.mean for p in predictions])  # (M, B, H, 2)
        mean = means.mean(axis=0)
        second = np.mean([p.cov + p.mean[..., :, None] * p.mean[..., None, :] for p in predictions], axis=0)
        return Prediction(mean, second - mean[..., :, None] * mean[..., None, :])
