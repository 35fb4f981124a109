"""A merge that keeps a way out: the lag vehicle's modes split into "yields" and "does not yield".

While the EV changes lanes with its centre still in its own lane, a K-mode forecast of the target
lane's lag vehicle (the nearest vehicle of that lane behind the EV) is split by what each mode's
mean does: it *yields* when its speed falls at least ``YIELD_DROP`` below the lag vehicle's kept
speed within ``YIELD_WINDOW_STEPS`` (the rule :mod:`povl.closed_loop.yielding` judges recorded lag
vehicles by). When both outcomes have at least ``MIN_BRANCH_PROBABILITY``, the merge planner plans
two branches that share their first ``SHARED_STEPS`` inputs (:meth:`MPCPlanner.plan_branches`): the
merge against the yielding modes, and the way out — back to the centre of its own lane, the lane's
end ahead — against the others. With one outcome, or without modes, the planner plans as it does
with one forecast: the same problem, the same plan.

**The way out constrains, it does not pull.** Each branch's constraints (leader, lag, lane, with
their slack penalties) count in full whatever its probability, so the shared input is one from
which the way out stays feasible if any is; the way out's preferences (back to its lane's centre,
the lane's speed) weigh only ``WAY_OUT_WEIGHT`` times its probability, the merge's the rest. With
the way out's cost weighted by its full probability, it drew the shared input towards staying: on
120 default scenarios (replay) the contingency planner merged 45.8 % against 63.3 % for the same
model with one plan, and with the weight at 0.1 it merges 63.3 %. The step reports whether the way
out holds (its branch needs no more than ``failsafe_slack`` on its leader constraint within the
stopping time). So the merge goes on only along inputs that keep a way out where one exists; where
none does, the EV's own lane is infeasible too (the way out is held to the own lane's leader and
end), and refusing the gap would only trade the merge for a fail-safe, so the merge goes on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

CONTINGENCY_VERSION = 2  # raised when contingency plans change (2: the way out constrains, WAY_OUT_WEIGHT)
YIELD_WINDOW_STEPS = 15  # [steps] 3 s at 5 Hz
YIELD_DROP = 1.0  # [m/s] below the kept speed that counts as yielding
MIN_BRANCH_PROBABILITY = 0.05  # an outcome less likely than this gets no branch
SHARED_STEPS = 1  # inputs the branches share: the one executed before the next plan
WAY_OUT_WEIGHT = 0.1  # the way out's cost weight per unit of its probability (the merge's: 1 - that)


@dataclass(frozen=True)
class ModeForecast:
    """A K-mode forecast of ``M`` vehicles (main-frame, as the planner's input).

    Attributes:
        positions: ``(M, K, H, 2)`` each mode's mean ``(s, d)`` [m]; sigma: ``(M, K, H, 2)`` its standard
            deviations [m]; probability: ``(M, K)`` the modes' probabilities (each row sums to 1).
    """

    positions: NDArray[np.float64]
    sigma: NDArray[np.float64]
    probability: NDArray[np.float64]


@dataclass(frozen=True)
class LagSplit:
    """The lag vehicle's forecast per outcome: row ``lag`` of the perceived vehicles; for "yields" and
    "does not yield" the moment-matched mean ``(H, 2)`` [m] and standard deviations ``(H, 2)`` [m] of
    their modes, and their probabilities."""

    lag: int
    yield_positions: NDArray[np.float64]
    yield_sigma: NDArray[np.float64]
    yield_probability: float
    other_positions: NDArray[np.float64]
    other_sigma: NDArray[np.float64]
    other_probability: float


def yields_along(ds: NDArray[np.float64], speed: NDArray[np.float64], dt: float,
                 window_steps: int = YIELD_WINDOW_STEPS, drop: float = YIELD_DROP) -> NDArray[np.bool_]:
    """``(...)`` whether trajectories yield: displacements along the road ``ds`` ``(..., H)`` [m] from
    now, against the kept speed ``speed`` (broadcast to ``ds[..., 0]``) [m/s]: the mean speed of some
    step within ``window_steps`` at least ``drop`` below it."""
    steps = np.diff(np.concatenate([np.zeros_like(ds[..., :1]), ds[..., :window_steps]], axis=-1), axis=-1) / dt
    return steps.min(axis=-1) <= np.asarray(speed) - drop


def moment_matched(positions: NDArray[np.float64], sigma: NDArray[np.float64], weight: NDArray[np.float64]
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Mean ``(H, 2)`` [m] and per-axis standard deviation ``(H, 2)`` [m] of the mixture of modes
    ``positions``, ``sigma`` ``(K, H, 2)`` with weights ``weight`` ``(K,)`` (normalised here)."""
    w = weight / weight.sum()
    mean = np.einsum("k,khc->hc", w, positions)
    second = np.einsum("k,khc->hc", w, sigma**2 + positions**2)
    return mean, np.sqrt(np.maximum(second - mean**2, 0.0))


def split_lag(modes: ModeForecast, lag: int, s_now: float, speed_now: float, dt: float) -> LagSplit | None:
    """Vehicle ``lag``'s modes split by outcome (``s_now`` [m], ``speed_now`` [m/s] its position and kept
    speed); ``None`` when one outcome has less than ``MIN_BRANCH_PROBABILITY``."""
    positions, sigma, probability = modes.positions[lag], modes.sigma[lag], modes.probability[lag]
    yields = yields_along(positions[..., 0] - s_now, np.array(speed_now), dt)
    p_yield = float(probability[yields].sum())
    p_other = float(probability[~yields].sum())
    if min(p_yield, p_other) < MIN_BRANCH_PROBABILITY:
        return None
    yield_mean, yield_std = moment_matched(positions[yields], sigma[yields], probability[yields])
    other_mean, other_std = moment_matched(positions[~yields], sigma[~yields], probability[~yields])
    total = p_yield + p_other
    return LagSplit(lag, yield_mean, yield_std, p_yield / total, other_mean, other_std, p_other / total)
