"""Calibrated safety margins: how many of its own standard deviations a forecaster's error really spans.

A forecaster's σ reaches the planner's constraints (leader, lag, gap acceptance) as a margin. Scaling σ
by one fixed κ treats every forecaster's σ as equally honest, which they are not: CV's σ is one
train-split RMS per step, POVL's is per sample and may be over- or under-confident. Split-conformal
calibration puts them on one footing: on the validation split (never trained on), per observation
length ``L`` and horizon step ``k``, the ``coverage`` quantile ``q[L, k, axis]`` of the normalised
error ``|e| / σ`` (along and across the path), with the finite-sample correction
``ceil((n + 1) coverage) / n``; the margin of a forecast is ``q[L, k] σ``. Whatever σ a forecaster
reports, its margin then holds the truth in ``coverage`` of the validation samples of that length and
step (``coverage`` 0.9 two-sided: the one side that matters for a leader or a lag vehicle holds in
about 95 %).

A length-and-step cell with fewer than ``MIN_CELL_SAMPLES`` samples takes the quantile over all
lengths at that step; lengths below the shortest validated one take its row (a vehicle observed once
gets CV's table through the fallback of :class:`~povl.closed_loop.forecasters.ModelForecaster`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from povl.features.config import FeatureConfig
from povl.features.split_samples import SplitSamples
from povl.models import Predictor

MARGIN_COVERAGE = 0.9
MIN_CELL_SAMPLES = 200
VALIDATION_SAMPLES = 20_000
MARGIN_MODES = ("scaled", "calibrated")  # kappa sigma, or kappa q[L, k] sigma


@dataclass(frozen=True)
class MarginTable:
    """Per observation length and horizon step, the multiple of σ that holds ``coverage`` of the errors.

    Attributes:
        quantile: ``(L_max, H, 2)`` for observation lengths 1..``L_max`` (row ``L - 1``), along and across.
        coverage: the share of validation errors inside ``quantile`` σ.
        samples: validation samples it was fitted on.
    """

    quantile: NDArray[np.float64]
    coverage: float
    samples: int

    def margin(self, sigma: NDArray[np.float64], lengths: NDArray[np.int64]) -> NDArray[np.float64]:
        """``(M, H, 2)`` margins [m] of forecasts with standard deviations ``sigma`` ``(M, H, 2)`` [m] of
        vehicles observed ``lengths`` ``(M,)`` steps."""
        rows = np.clip(np.asarray(lengths, np.int64), 1, len(self.quantile)) - 1
        return self.quantile[rows] * sigma


def conformal_quantile(scores: NDArray[np.float64], coverage: float, axis: int = 0) -> NDArray[np.float64]:
    """The split-conformal ``coverage`` quantile of ``scores`` along ``axis``: the
    ``ceil((n + 1) coverage)``-th smallest of the ``n`` scores (the largest where that exceeds ``n``)."""
    n = scores.shape[axis]
    rank = min(int(np.ceil((n + 1) * coverage)), n)
    return np.sort(scores, axis=axis).take(rank - 1, axis=axis)


def fit_margin_table(predictor: Predictor, samples: SplitSamples, config: FeatureConfig,
                     coverage: float = MARGIN_COVERAGE, max_samples: int = VALIDATION_SAMPLES,
                     seed: int = 0) -> MarginTable | None:
    """``predictor``'s margin table from up to ``max_samples`` seeded samples of ``samples`` (a
    validation split; ``None`` when it is empty)."""
    if len(samples) == 0:
        return None
    batch, _ = samples.batch(samples.draw(np.random.default_rng([seed, 31]), min(max_samples, len(samples))))
    prediction = predictor.predict(batch)
    sigma = np.sqrt(np.maximum(np.diagonal(prediction.cov, axis1=-2, axis2=-1), 1e-12))
    scores = np.abs(batch.future.astype(np.float64) - prediction.mean) / sigma  # (B, H, 2)
    pooled = conformal_quantile(scores, coverage)
    table = np.repeat(pooled[None], config.max_observation, axis=0)
    lengths = np.asarray(batch.observation_length, np.int64)
    validated = [length for length in range(1, config.max_observation + 1)
                 if (lengths == length).sum() >= MIN_CELL_SAMPLES]
    for length in validated:
        table[length - 1] = conformal_quantile(scores[lengths == length], coverage)
    if validated:
        table[: validated[0] - 1] = table[validated[0] - 1]
    return MarginTable(table, coverage, len(lengths))


def fit_margin_tables(predictors: Sequence[Predictor], samples: SplitSamples, config: FeatureConfig,
                      coverage: float = MARGIN_COVERAGE) -> dict[str, MarginTable]:
    """The margin table of each of ``predictors`` by name (none without validation samples)."""
    tables = {p.name: fit_margin_table(p, samples, config, coverage) for p in predictors}
    return {name: table for name, table in tables.items() if table is not None}


def gaussian_quantile(coverage: float = MARGIN_COVERAGE) -> float:
    """The ``coverage`` quantile of ``|z|`` for a standard normal ``z``: the margin multiple of a
    forecast whose error is Gaussian with the σ it reports (the noisy GT forecasters)."""
    from statistics import NormalDist

    return NormalDist().inv_cdf(0.5 + 0.5 * coverage)
