"""Multimodal POVL: K = 1 is the unimodal model, the mixture's moments, and a real training on a fork."""

from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from povl.errors import PovlInputError
from povl.features.config import FEATURE_NAMES
from povl.models import MODEL_PRESETS, POVL, TRAIN_PRESETS, FastPOVL, bivariate_nll, load_checkpoint
from povl.models.mixture import mixture_nll, mode_loss, moment_match, sample_unimodal

TINY = MODEL_PRESETS["tiny"]
V_S = FEATURE_NAMES.index("longitudinal_velocity")


def _inputs(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, TINY.max_observation, TINY.n_features, generator=g)
    obs[..., V_S] = 20.0 + obs[..., V_S]
    mask = torch.zeros(batch, TINY.max_observation, dtype=torch.bool)
    mask[: batch // 2, : TINY.max_observation - 2] = True  # half of them observed for 2 steps only
    return obs, mask


@pytest.mark.parametrize("decoder", ["one_pass", "autoregressive"])
def test_one_mode_is_the_unimodal_model(decoder: str) -> None:
    torch.manual_seed(0)
    model = POVL(replace(TINY, decoder=decoder)).eval()
    obs, mask = _inputs(16)
    with torch.no_grad():
        params = model(obs, mask)
        modes, log_prob = model.forward_modes(obs, mask)
    assert modes.shape == (16, 1, TINY.horizon, 5) and torch.equal(modes[:, 0], params)
    assert torch.equal(log_prob, torch.zeros(16, 1))
    target = params[..., :2] + 0.7
    per_step = bivariate_nll(params, target).mean(dim=-1)
    for kind in ("mixture", "wta"):
        torch.testing.assert_close(mode_loss(kind, modes, log_prob, target), per_step)
    torch.testing.assert_close(moment_match(modes, log_prob), params)
    assert not hasattr(model, "mode_logits"), "K = 1 has no parameters the unimodal model lacks"


def test_the_moment_matched_gaussian_has_the_mixtures_mean_and_covariance() -> None:
    g = torch.Generator().manual_seed(3)
    k, horizon = 3, 4
    params = torch.cat([torch.randn(2, k, horizon, 2, generator=g) * 3,
                        0.5 + torch.rand(2, k, horizon, 2, generator=g),
                        torch.rand(2, k, horizon, 1, generator=g) * 1.6 - 0.8], dim=-1).double()
    log_prob = torch.log_softmax(torch.randn(2, k, generator=g), dim=-1).double()
    matched = moment_match(params, log_prob)
    draws = 400_000  # Monte Carlo from the mixture, independently of the formula
    mode = torch.multinomial(log_prob.exp(), draws, replacement=True, generator=g)  # (2, draws)
    chosen = params[torch.arange(2)[:, None], mode]  # (2, draws, H, 5)
    z = torch.randn(2, draws, horizon, 2, generator=g, dtype=torch.float64)
    mu, sigma, rho = chosen[..., :2], chosen[..., 2:4], chosen[..., 4]
    x = mu[..., 0] + sigma[..., 0] * z[..., 0]
    y = mu[..., 1] + sigma[..., 1] * (rho * z[..., 0] + torch.sqrt(1 - rho**2) * z[..., 1])
    np.testing.assert_allclose(matched[..., 0], x.mean(dim=1), atol=0.03)
    np.testing.assert_allclose(matched[..., 1], y.mean(dim=1), atol=0.03)
    np.testing.assert_allclose(matched[..., 2], x.std(dim=1), rtol=0.01)
    np.testing.assert_allclose(matched[..., 3], y.std(dim=1), rtol=0.01)
    empirical_rho = ((x - x.mean(1, keepdim=True)) * (y - y.mean(1, keepdim=True))).mean(1) / (x.std(1) * y.std(1))
    np.testing.assert_allclose(matched[..., 4], empirical_rho, atol=0.01)


def test_samples_of_a_unimodal_forecast_follow_its_gaussian() -> None:
    params = torch.tensor([[[1.0, -2.0, 2.0, 0.5, 0.6]] * 3], dtype=torch.float64)  # (1, 3 steps, 5)
    draws = sample_unimodal(params, 200_000, torch.Generator().manual_seed(0))[0]  # (S, H, 2)
    assert draws.shape == (200_000, 3, 2)
    np.testing.assert_allclose(draws.mean(dim=0), params[0, :, :2], atol=0.02)
    np.testing.assert_allclose(draws.std(dim=0), params[0, :, 2:4], rtol=0.01)
    assert torch.equal(draws[:, 0], draws[:, 2]), "one draw per trajectory, the steps' errors fully correlated"


def _fork(batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Vehicles observed alike at 20 m/s whose futures fork: half drift 3 m left by 5 s, half 3 m
    right (so no single Gaussian can be sharp, and no input tells the branches apart)."""
    obs, mask = _inputs(batch)
    obs = obs[:1].expand_as(obs).clone()
    mask = mask[:1].expand_as(mask).clone()
    t = TINY.step_s * torch.arange(1, TINY.horizon + 1)
    side = torch.where(torch.rand(batch, generator=torch.Generator().manual_seed(seed + 1)) < 0.5, 1.0, -1.0)
    future = torch.stack([obs[:, -1, V_S, None] * t, side[:, None] * 3.0 * t / t[-1]], dim=-1)
    return obs, mask, future


@functools.cache
def _trained_on_a_fork(modes: int, loss: str) -> POVL:
    """A tiny model trained for 400 steps on :func:`_fork` (K = 1 trains the same with either loss)."""
    torch.manual_seed(0)
    model = POVL(replace(TINY, modes=modes, dropout=0.0))
    obs, mask, future = _fork(256, 0)
    scale = torch.sqrt(((future - model.prior(obs)) ** 2).mean(dim=0)).clamp_min(0.01)
    model.set_normalisation(torch.zeros(TINY.n_features), torch.ones(TINY.n_features) * 5.0, scale)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(400):
        modes_, log_prob = model.forward_modes(obs, mask)
        value = mode_loss(loss, modes_, log_prob, future).mean()
        optimizer.zero_grad()
        value.backward()
        optimizer.step()
    return model.eval()


@pytest.mark.parametrize("loss", ["wta", "mixture"])
def test_a_two_mode_model_learns_both_branches_of_a_fork(loss: str) -> None:
    models = {1: _trained_on_a_fork(1, "mixture"), 2: _trained_on_a_fork(2, loss)}
    test_obs, test_mask, test_future = _fork(512, 10)
    with torch.no_grad():
        modes, log_prob = models[2].forward_modes(test_obs, test_mask)
        single = models[1](test_obs, test_mask)
    final_error = (modes[:, :, -1, :2] - test_future[:, None, -1]).norm(dim=-1)  # (B, 2)
    min_fde = final_error.min(dim=1).values.mean()
    unimodal_fde = (single[:, -1, :2] - test_future[:, -1]).norm(dim=-1).mean()
    assert unimodal_fde > 2.5, "a single Gaussian can only predict the middle"
    assert min_fde < 1.0, f"minFDE_2 {min_fde:.2f} m: one mode for each branch"
    assert set(modes[:, :, -1, 1].mean(dim=0).sign().tolist()) == {-1.0, 1.0}, "one mode left, one right"
    probability = log_prob.exp().mean(dim=0)
    assert (probability - 0.5).abs().max() < 0.15, f"the branches are equally likely, got {probability.tolist()}"
    mixture = mixture_nll(modes, log_prob, test_future).mean()
    unimodal = bivariate_nll(single, test_future).mean()
    assert mixture < unimodal - 0.5, f"mixture NLL {mixture:.2f} against one Gaussian's {unimodal:.2f}"


@pytest.mark.parametrize("decoder", ["one_pass", "autoregressive"])
def test_a_k_mode_forward_is_the_moment_matched_mixture_of_its_modes(decoder: str) -> None:
    torch.manual_seed(1)
    model = POVL(replace(TINY, modes=3, decoder=decoder)).eval()
    obs, mask = _inputs(8)
    with torch.no_grad():
        modes, log_prob = model.forward_modes(obs, mask)
        params = model(obs, mask)
    assert modes.shape == (8, 3, TINY.horizon, 5) and log_prob.shape == (8, 3)
    torch.testing.assert_close(log_prob.exp().sum(dim=-1), torch.ones(8))
    assert not torch.allclose(modes[:, 0, :, :2], modes[:, 1, :, :2]), "the modes start apart"
    torch.testing.assert_close(params, moment_match(modes, log_prob))
    if decoder == "one_pass":
        torch.testing.assert_close(FastPOVL(model)(obs, mask), params, atol=1e-4, rtol=1e-4)


def test_povl_train_saves_a_k_mode_checkpoint_that_exports_with_its_modes(short_prepared: Path, tmp_path: Path) -> None:
    from povl.train import train

    result = train(short_prepared, tmp_path / "k3", replace(TINY, modes=3),
                   replace(TRAIN_PRESETS["tiny"], max_iterations=20, mode_loss="mixture"), progress=False)
    model, meta = load_checkpoint(result.out_dir / "best")
    assert model.config.modes == 3 and meta["train"]["mode_loss"] == "mixture"
    assert np.isfinite(result.best_val_rmse)
    from povl.models import NeuralPredictor, export_onnx
    from povl.models.export import OnnxPredictor
    from povl.models.predictor import Prediction

    info = export_onnx(model, meta, tmp_path / "k3.onnx")
    assert info["fp32_max_deviation_m"] < 1e-3
    onnx_model = OnnxPredictor(tmp_path / "k3.onnx")
    assert onnx_model.modes == 3
    from povl.features import FeatureConfig, open_prepared
    from povl.features.split_samples import SplitSamples

    manifest, recordings = open_prepared(short_prepared)
    test = SplitSamples([r for r in recordings if r.split == "test"], FeatureConfig.from_json(manifest["config"]))
    batch, _ = test.batch(test.draw(np.random.default_rng(0), 256))
    got, expected = onnx_model.predict(batch), NeuralPredictor(model).predict(batch)
    assert isinstance(got, Prediction) and got.modes == expected.modes == 3
    np.testing.assert_allclose(got.mode_probability, expected.mode_probability, atol=1e-4)
    np.testing.assert_allclose(got.mode_mean, expected.mode_mean, atol=1e-3)
    np.testing.assert_allclose(got.mean, expected.mean, atol=1e-3)
    with pytest.raises(PovlInputError, match="precision"):
        export_onnx(model, meta, tmp_path / "k3-int4.onnx", precision="int4")


def test_gaussian_params_invert_the_covariance() -> None:
    from povl.models.predictor import covariance, gaussian_params

    rng = np.random.default_rng(0)
    params = np.concatenate([rng.normal(size=(7, 25, 2)), rng.uniform(0.1, 3.0, (7, 25, 2)),
                             rng.uniform(-0.9, 0.9, (7, 25, 1))], axis=-1)
    np.testing.assert_allclose(gaussian_params(params[..., :2], covariance(params[..., 2:4], params[..., 4])),
                               params, rtol=1e-12)


@pytest.mark.parametrize("decoder", ["one_pass", "autoregressive"])
def test_one_pass_gives_the_forecast_and_its_modes(decoder: str) -> None:
    torch.manual_seed(0)
    model = POVL(replace(TINY, modes=3, decoder=decoder)).eval()
    obs, mask = _inputs(8)
    with torch.no_grad():
        params, modes, log_prob = model.forecast_and_modes(obs, mask)
        torch.testing.assert_close(params, model(obs, mask))
        expected_modes, expected_log_prob = model.forward_modes(obs, mask)
    torch.testing.assert_close(modes, expected_modes)
    torch.testing.assert_close(log_prob, expected_log_prob)


def test_povl_predict_and_view_carry_a_k_mode_models_modes(short_dataset: Path, short_prepared: Path,
                                                           tmp_path: Path) -> None:
    """The forecast file of a 2-mode model: per forecast the moment-matched rows (mode -1, probability 1)
    and each mode's rows with probabilities summing to 1; the viewer makes one layer of each."""
    import pandas as pd

    from povl.online.forecast import predict_recording
    from povl.train import train
    from povl.view import build_view

    result = train(short_prepared, tmp_path / "k2", replace(TINY, modes=2),
                   replace(TRAIN_PRESETS["tiny"], max_iterations=20), progress=False)
    tracks = short_dataset / "data" / "03_tracks.csv"
    out = tmp_path / "forecasts.parquet"
    summary = predict_recording(tracks, result.out_dir / "best", out, progress=False)
    table = pd.read_parquet(out)
    assert summary["modes"] == 2 and summary["forecasts"] > 1000
    assert sorted(table["mode"].unique().tolist()) == [-1, 0, 1]
    assert len(table) == 3 * summary["forecasts"] * 25
    mixture = table[table["mode"] == -1]
    assert (mixture["probability"] == 1.0).all()
    first_step = table[(table["step"] == 1) & (table["mode"] >= 0)]
    sums = first_step.groupby(["track_id", "frame"])["probability"].sum()
    np.testing.assert_allclose(sums.to_numpy(), 1.0, atol=1e-5)
    assert (table.groupby(["track_id", "frame", "mode"])["probability"].nunique() == 1).all(), \
        "a mode's probability is one number per forecast"
    assert np.isfinite(table[["x", "y", "cov_xx", "cov_xy", "cov_yy"]].to_numpy()).all()
    view = build_view(tracks, tmp_path / "view.html", [out], end_s=20.0)
    assert view["forecast_layers"] == 3


def test_povl_plan_with_a_k_mode_model_plans_it_with_one_plan_and_with_contingencies(
        short_prepared: Path, tmp_path: Path) -> None:
    """--modes-model adds POVL-K (the moment-matched forecast) and POVL-KC (the modes, handed to the
    contingency planner); the forecaster hands the planner every vehicle's modes, summing to 1."""
    import json

    from povl.closed_loop.forecasters import ModelForecaster
    from povl.closed_loop.params import ClosedLoopParams
    from povl.closed_loop.perception import kinematics_of
    from povl.closed_loop.scenario_runner import ClosedLoop
    from povl.closed_loop.scenarios import find_merge_scenarios, load_scene
    from povl.closed_loop.world import ReplayWorld
    from povl.features import FeatureConfig, open_prepared
    from povl.models import NeuralPredictor
    from povl.train import train
    from tests.conftest import run_povl

    result = train(short_prepared, tmp_path / "k2", replace(TINY, modes=2),
                   replace(TRAIN_PRESETS["tiny"], max_iterations=20), progress=False)
    checkpoint = result.out_dir / "best"
    manifest, recordings = open_prepared(short_prepared)
    config = FeatureConfig.from_json(manifest["config"])
    test = next(r for r in recordings if r.split == "test")
    scene = load_scene(test, next(m for m in manifest["recordings"] if m["recording_id"] == test.recording_id), 0.2)
    scenario = find_merge_scenarios(scene)[0]
    world = ReplayWorld(scene)
    perception = ClosedLoop(ClosedLoopParams(), config).warm_perception(scene, scenario, world)
    seen = perception.observe(scenario.start_step, world.others(), kinematics_of(world.replaced()))
    model, _ = load_checkpoint(checkpoint)
    forecaster = ModelForecaster(NeuralPredictor(model), config, with_modes=True)
    forecast = forecaster.forecast(scene, seen)
    m = len(forecast.positions)
    assert m > 0 and forecast.modes is not None
    assert forecast.modes.positions.shape == (m, 2, 25, 2) and np.isfinite(forecast.modes.positions).all()
    np.testing.assert_allclose(forecast.modes.probability.sum(axis=1), 1.0, atol=1e-6)
    forecaster.warm_up()  # what a study worker does before it forks: the forecasts stay as they were
    again = forecaster.forecast(scene, seen)
    np.testing.assert_array_equal(again.positions, forecast.positions)
    np.testing.assert_array_equal(again.modes.positions, forecast.modes.positions)
    from povl.study.config import StudyConfig
    from povl.study.runner import _WORKER, ForecastCalibration, _init_worker

    _init_worker(StudyConfig(short_prepared, None, modes_checkpoint=checkpoint), ForecastCalibration(None), None)
    assert _WORKER["loop"].merge_planner.contingency_ready, \
        "a worker planning with modes builds the two-branch problem before its first step (and its forks)"
    _WORKER.clear()
    out = tmp_path / "study"
    result = run_povl("plan", "--data", str(short_prepared), "--no-model", "--modes-model", str(checkpoint),
                      "--max-scenarios", "2", "--workers", "1", "--out", str(out))
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"POVL-K", "POVL-KC"} <= set(metrics["forecasters"])
    assert "POVL-K-POVL-KC" in metrics["paired"]
