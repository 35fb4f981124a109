"""Calibrated safety margins: conformal quantiles of each forecaster's normalised error on real samples."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from povl.closed_loop.margins import MarginTable, conformal_quantile, fit_margin_table, gaussian_quantile
from povl.closed_loop.scenario_runner import ClosedLoopParams
from povl.eval.evaluate import calibration_batch
from povl.features import FeatureConfig, open_prepared
from povl.features.split_samples import SplitSamples
from povl.models import KinematicPredictor
from povl.study.config import StudyConfig
from povl.study.runner import run


def test_the_conformal_quantile_takes_the_corrected_rank() -> None:
    scores = np.random.default_rng(0).permutation(np.arange(1.0, 101.0))
    assert conformal_quantile(scores, 0.9) == 91.0  # ceil(101 * 0.9) = 91st smallest
    assert conformal_quantile(scores, 0.999) == 100.0  # beyond n: the largest
    assert abs(gaussian_quantile(0.9) - 1.6449) < 1e-3


@pytest.fixture(scope="module")
def splits(short_prepared: Path) -> tuple[FeatureConfig, SplitSamples, SplitSamples, KinematicPredictor]:
    manifest, recordings = open_prepared(short_prepared)
    config = FeatureConfig.from_json(manifest["config"])
    cv = KinematicPredictor("cv", config.horizon, 1.0 / config.sample_rate_hz)
    cv.calibrate(calibration_batch(recordings, config))
    val = SplitSamples([r for r in recordings if r.split == "val"], config)
    test = SplitSamples([r for r in recordings if r.split == "test"], config)
    return config, val, test, cv


def _coverage(table: MarginTable, predictor: KinematicPredictor, samples: SplitSamples) -> np.ndarray:
    batch, _ = samples.batch(samples.draw(np.random.default_rng(7), min(20_000, len(samples))))
    prediction = predictor.predict(batch)
    sigma = np.sqrt(np.diagonal(prediction.cov, axis1=-2, axis2=-1))
    margin = table.margin(sigma, batch.observation_length)
    return (np.abs(batch.future - prediction.mean) <= margin).mean(axis=0)  # (H, 2)


def test_cv_s_margins_hold_their_coverage_on_held_out_recordings(splits) -> None:
    config, val, test, cv = splits
    table = fit_margin_table(cv, val, config)
    assert table is not None and table.quantile.shape == (config.max_observation, config.horizon, 2)
    own = _coverage(table, cv, val)  # another draw of the validation split
    assert (np.abs(own - 0.9) < 0.03).all(), own
    held_out = _coverage(table, cv, test)
    assert (held_out[4:] > 0.8).all() and (held_out[4:] < 0.98).all(), held_out


def test_a_margin_does_not_depend_on_the_scale_of_the_sigma_it_calibrates(splits) -> None:
    config, val, _, cv = splits
    shy = KinematicPredictor("cv", config.horizon, 1.0 / config.sample_rate_hz, sigma=10.0 * cv.sigma)
    honest, inflated = fit_margin_table(cv, val, config), fit_margin_table(shy, val, config)
    assert honest is not None and inflated is not None
    np.testing.assert_allclose(inflated.quantile * 10.0, honest.quantile, rtol=1e-6)
    sigma = np.broadcast_to(cv.sigma, (3, config.horizon, 2))
    lengths = np.array([1, 5, 15])
    np.testing.assert_allclose(inflated.margin(10.0 * sigma, lengths), honest.margin(sigma, lengths), rtol=1e-6)


def test_a_study_with_calibrated_margins_runs_and_reports_them(short_prepared: Path, small_checkpoint: Path,
                                                               tmp_path: Path) -> None:
    config = StudyConfig(short_prepared, small_checkpoint, max_scenarios=1, figures=False, margins="calibrated",
                         params=ClosedLoopParams())
    metrics = run(config, tmp_path / "study", workers=1)
    assert metrics["margins"] == "calibrated"
    assert set(metrics["margin_quantiles"]) == {"CV", "POVL"}
    for table in metrics["margin_quantiles"].values():
        assert table["coverage"] == 0.9 and table["samples"] > 1000
        assert all(np.isfinite(v).all() and (np.asarray(v) > 0).all() for v in table["quantile_at_5s"])
    assert {r["forecaster"] for r in metrics["closed_loop"]} == {"GT", "CV", "POVL"}
    assert next(r for r in metrics["closed_loop"] if r["forecaster"] == "GT")["at_fault"] == 0


def test_the_self_check_plans_with_gt_displaced_as_each_forecaster_errs(short_prepared: Path, small_checkpoint: Path,
                                                                        tmp_path: Path) -> None:
    config = StudyConfig(short_prepared, small_checkpoint, max_scenarios=2, figures=False, self_check=True)
    metrics = run(config, tmp_path / "study", workers=1)
    names = [r["forecaster"] for r in metrics["closed_loop"]]
    assert names == ["GT", "GT~POVL", "GT~CV", "CV", "POVL"]
    check = metrics["self_check"]
    assert check["order"] == ["GT", "GT~POVL", "GT~CV"] and len(check["steps"]) == 2
    povl, cv = (np.asarray(check["error_profiles_at_5s_m"][n]) for n in ("POVL", "CV"))
    assert (povl > 0).all() and povl[0] < cv[0], "POVL errs less than CV along the road at 5 s"
    assert isinstance(check["ranked"], bool) and isinstance(check["separated"], bool)
    assert "Self-check (replay world)" in (tmp_path / "study" / "table.md").read_text()
