"""The sigma calibration fitted on validation samples and applied inside the model."""

from __future__ import annotations

import numpy as np
import torch

from povl.models import POVL, ModelConfig
from povl.models.povl import calibrate
from povl.train import fit_sigma_calibration
from povl.train.validation import IDEAL_COVERAGE, fit_worst_case_calibration


def coverage(error: np.ndarray, sigma: np.ndarray, factor: float, floor: float, scale: np.ndarray) -> tuple:
    var = (factor * sigma) ** 2 + (floor * scale) ** 2
    m2 = (error**2 / var).sum(-1)
    return float(np.mean(m2 <= 1.0)), float(np.mean(m2 <= 4.0))


def test_a_gaussian_stated_too_narrow_gets_its_true_width_back() -> None:
    rng = np.random.default_rng(0)
    n, horizon = 20_000, 3
    sigma = np.broadcast_to(np.array([0.5, 0.1]), (n, horizon, 2)).copy()
    error = rng.normal(size=(n, horizon, 2)) * sigma * 2.0  # the truth is twice as wide
    scale = np.broadcast_to(np.array([1.0, 0.2]), (horizon, 2))  # the residual's RMS
    factor, floor = fit_sigma_calibration(error, sigma, np.zeros((n, horizon)), scale)
    np.testing.assert_allclose(factor, 2.0, rtol=0.05)
    assert np.all(floor <= 0.1)  # at most a trace of floor: sampling noise


def test_over_confident_samples_are_widened_to_both_target_shares() -> None:
    rng = np.random.default_rng(1)
    n = 20_000
    scale = np.array([[1.0, 0.2]])
    sigma = np.where(rng.random((n, 1, 1)) < 0.8, 0.05, 1.0) * np.array([1.0, 0.2])  # 80 % claim to be sure
    error = rng.normal(size=(n, 1, 2)) * np.array([1.0, 0.2]) * np.where(sigma[..., :1] < 0.5, 0.3, 1.0)
    before = coverage(error, sigma, 1.0, 0.0, scale)
    factor, floor = fit_sigma_calibration(error, sigma, np.zeros((n, 1)), scale)
    after = coverage(error, sigma, factor[0], floor[0], scale)
    assert before[0] < 0.3 and floor[0] > 0.05
    assert abs(after[0] - 0.393) < 0.05 and abs(after[1] - 0.865) < 0.05


def test_the_worst_case_fit_splits_the_difference_between_two_sets() -> None:
    rng = np.random.default_rng(2)
    n = 20_000
    scale = np.array([[1.0, 0.2]])
    sigma = np.broadcast_to(np.array([0.5, 0.1]), (n, 1, 2)).copy()
    exact = (rng.normal(size=(n, 1, 2)) * sigma, sigma, np.zeros((n, 1)))  # stated widths right
    wider = (rng.normal(size=(n, 1, 2)) * sigma * 1.6, sigma, np.zeros((n, 1)))  # 1.6 times wider
    alone = fit_sigma_calibration(*exact, scale)
    np.testing.assert_array_equal(fit_worst_case_calibration([exact], scale)[0], alone[0])
    def worst(fit: tuple[np.ndarray, np.ndarray]) -> list[float]:
        return [max(abs(c - t) for c, t in zip(coverage(e, s, fit[0][0], fit[1][0], scale), IDEAL_COVERAGE,
                                                  strict=True)) for e, s, _ in (exact, wider)]

    both = fit_worst_case_calibration([exact, wider], scale)
    assert alone[0][0] < both[0][0] < fit_sigma_calibration(*wider, scale)[0][0]
    balanced = worst(both)
    assert abs(balanced[0] - balanced[1]) < 0.05  # neither set is given up for the other
    assert max(balanced) < min(max(worst(alone)), max(worst(fit_sigma_calibration(*wider, scale)))) - 0.1


def test_the_model_applies_its_calibration_and_training_starts_without_one() -> None:
    sigma = torch.tensor([[[2.0, 0.5]]])
    rho = torch.tensor([[[0.5]]])
    same = calibrate(sigma, rho, torch.tensor(1.0), torch.tensor(0.0))
    torch.testing.assert_close(same[0], sigma)
    torch.testing.assert_close(same[1], rho)
    wide, rho_wide = calibrate(sigma, rho, torch.tensor(2.0), torch.tensor([[0.3, 0.4]]))
    torch.testing.assert_close(wide, torch.tensor([[[(16 + 0.09) ** 0.5, (1 + 0.16) ** 0.5]]]))
    torch.testing.assert_close(rho_wide, rho * 4.0 / (wide[..., :1] * wide[..., 1:]))  # the covariance is kept
    model = POVL(ModelConfig(d_model=16, n_heads=2, feed_forward=32))
    assert torch.all(model.sigma_calibration == 1) and torch.all(model.sigma_floor == 0)
