"""Scores of multimodal forecasts (K modes with probabilities) and of K samples of unimodal ones.

Errors are Euclidean distances of the displacements ``(ds, dd)`` [m] in the target's path frame
(the frame the models predict in); on the benchmark's gently curved roads they are within a few
centimetres of Cartesian ones. Per sample:

* ``min_ade``: the smallest over the modes of the mean error over the horizon; ``min_fde``: the
  smallest final (5-s) error; ``miss``: whether ``min_fde`` exceeds ``MISS_DISTANCE_M``;
* ``nll``: the mixture's negative log-likelihood of the whole future, per step;
* ``top_probability`` and ``top_is_best``: the probability of the most likely mode, and whether that
  mode is the one closest to the truth (minADE) — what a calibrated model's top probability predicts.

A unimodal forecast is scored by K trajectories drawn from its Gaussian (one draw per trajectory,
:func:`povl.models.mixture.sample_unimodal`), so that minADE_K compares like with like; its NLL is
its own Gaussian's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from povl.models.gaussian import bivariate_nll
from povl.models.mixture import mixture_nll, sample_unimodal

MISS_DISTANCE_M = 2.0
RELIABILITY_BINS = 10


@dataclass(frozen=True)
class ModeScores:
    """Per-sample scores ``(S,)`` of one forecaster (see the module); ``top_probability`` and
    ``top_is_best`` only for forecasts with modes (``None`` for samples of a unimodal one)."""

    min_ade: NDArray[np.float64]
    min_fde: NDArray[np.float64]
    miss: NDArray[np.float64]
    nll: NDArray[np.float64]
    top_probability: NDArray[np.float64] | None = None
    top_is_best: NDArray[np.float64] | None = None

    def means(self) -> dict[str, float]:
        """Each score's mean over the samples (the ones this forecaster has)."""
        return {name: float(np.mean(value)) for name in SCORE_NAMES if (value := getattr(self, name)) is not None}


SCORE_NAMES = ("min_ade", "min_fde", "miss", "nll", "top_probability", "top_is_best")
INTERVAL_SCORES = ("min_ade", "min_fde", "miss", "nll")  # the scores every forecaster has


def _errors(means: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(S, K)`` mean and final displacement errors [m] of trajectories ``(S, K, H, 2)``."""
    error = (means - target[:, None]).norm(dim=-1)
    return error.mean(dim=-1), error[..., -1]


def score_modes(params: torch.Tensor, log_prob: torch.Tensor, target: torch.Tensor) -> ModeScores:
    """Scores of modes ``(S, K, H, 5)`` with log-probabilities ``(S, K)`` against ``target`` ``(S, H, 2)``."""
    params, log_prob, target = params.double(), log_prob.double(), target.double()
    ade, fde = _errors(params[..., :2], target)
    min_fde = fde.min(dim=-1).values
    top_is_best = log_prob.argmax(dim=-1) == ade.argmin(dim=-1)
    return ModeScores(
        ade.min(dim=-1).values.numpy(), min_fde.numpy(), (min_fde > MISS_DISTANCE_M).double().numpy(),
        mixture_nll(params, log_prob, target).numpy(), log_prob.max(dim=-1).values.exp().numpy(),
        top_is_best.double().numpy(),
    )


def score_samples(params: torch.Tensor, target: torch.Tensor, samples: int, seed: int = 0) -> ModeScores:
    """Scores of a unimodal forecast ``(S, H, 5)``: ``samples`` trajectories drawn from it stand for the
    modes in the distance scores; the NLL is the Gaussian's own."""
    params, target = params.double(), target.double()
    ade, fde = _errors(sample_unimodal(params, samples, torch.Generator().manual_seed(seed)), target)
    min_fde = fde.min(dim=-1).values
    return ModeScores(ade.min(dim=-1).values.numpy(), min_fde.numpy(), (min_fde > MISS_DISTANCE_M).double().numpy(),
                      bivariate_nll(params, target).mean(dim=-1).numpy())


def reliability_table(top_probability: NDArray[np.float64], top_is_best: NDArray[np.float64],
                      min_samples: int = 1000) -> dict[str, object]:
    """The top mode's probability against how often it is the best mode, per decile of that probability
    (``[0, 0.1), ..., [0.9, 1]``), and the expected calibration error over all bins.

    Returns ``{"bins": [{"low", "high", "samples", "mean_probability", "hit_rate", "gap", "judged"}],
    "ece": float}``; ``judged`` is whether the bin holds at least ``min_samples`` samples.
    """
    edges = np.linspace(0.0, 1.0, RELIABILITY_BINS + 1)
    which = np.clip(np.digitize(top_probability, edges[1:-1]), 0, RELIABILITY_BINS - 1)
    bins, ece = [], 0.0
    for b in range(RELIABILITY_BINS):
        chosen = which == b
        count = int(chosen.sum())
        if count == 0:
            continue
        mean_p, hit = float(top_probability[chosen].mean()), float(top_is_best[chosen].mean())
        ece += count / len(top_probability) * abs(mean_p - hit)
        bins.append({"low": float(edges[b]), "high": float(edges[b + 1]), "samples": count,
                     "mean_probability": mean_p, "hit_rate": hit, "gap": hit - mean_p,
                     "judged": count >= min_samples})
    return {"bins": bins, "ece": ece}


def bootstrap_mean(values: NDArray[np.float64], track: NDArray[np.int64], weights: NDArray[np.float64]
                   ) -> list[float]:
    """95 % interval of the mean of ``values`` ``(S,)``, resampling whole tracks (``track`` ``(S,)`` in
    ``0..T-1``, ``weights`` ``(D, T)`` resample multiplicities)."""
    n_tracks = weights.shape[1]
    sums = np.bincount(track, weights=values, minlength=n_tracks)
    counts = np.bincount(track, minlength=n_tracks).astype(np.float64)
    means = (weights @ sums) / np.maximum(weights @ counts, 1.0)
    return np.percentile(means, [2.5, 97.5]).tolist()
