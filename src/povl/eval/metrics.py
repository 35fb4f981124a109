"""Prediction metrics: RMSE in two labelled definitions, ADE, FDE and NLL.

* **at-step** RMSE at horizon ``k``: ``sqrt(mean over samples of e_k^2)``, the error *at* step k.
* **cumulative** RMSE to horizon ``k``: ``sqrt(mean over samples and steps j <= k of e_j^2)``, the
  authors' code's definition (the paper's CV and POVL rows have this shape).

``e_j`` is the Euclidean distance [m] in Cartesian coordinates between predicted and true centre.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


def rmse_at_step(squared: NDArray[np.float64], steps: list[int]) -> list[float]:
    """At-step RMSE [m] at each 1-based step of ``steps``; ``squared`` is ``(N, H)`` [m^2]."""
    return [float(np.sqrt(squared[:, k - 1].mean())) for k in steps]


def rmse_cumulative(squared: NDArray[np.float64], steps: list[int]) -> list[float]:
    """Cumulative RMSE [m] over steps 1..k for each ``k`` of ``steps``."""
    return [float(np.sqrt(squared[:, :k].mean())) for k in steps]


def ade_fde(squared: NDArray[np.float64]) -> tuple[float, float]:
    """Average and final displacement error [m]."""
    dist = np.sqrt(squared)
    return float(dist.mean()), float(dist[:, -1].mean())


def gaussian_nll(mean: NDArray[np.float64], cov: NDArray[np.float64], target: NDArray[np.float64]) -> float:
    """Mean NLL [nats] of ``target`` ``(N, H, 2)`` under ``N(mean, cov)`` (``cov`` ``(N, H, 2, 2)``)."""
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = np.maximum(a * c - b * b, 1e-12)
    dx, dy = target[..., 0] - mean[..., 0], target[..., 1] - mean[..., 1]
    quad = (c * dx * dx - 2 * b * dx * dy + a * dy * dy) / det
    return float(np.mean(math.log(2 * math.pi) + 0.5 * np.log(det) + 0.5 * quad))


def squared_mahalanobis(mean: NDArray[np.float64], cov: NDArray[np.float64], truth: NDArray[np.floating]
                        ) -> NDArray[np.float64]:
    """``(B, H)`` squared Mahalanobis distance of the true displacement from each predicted Gaussian."""
    err = np.asarray(truth, np.float64) - mean
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = np.maximum(a * c - b * b, 1e-18)
    return (c * err[..., 0] ** 2 - 2 * b * err[..., 0] * err[..., 1] + a * err[..., 1] ** 2) / det
