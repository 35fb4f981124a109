"""POVL, its loss, the baselines and checkpoints."""

from __future__ import annotations

import dataclasses
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from povl.data import HighdRoad
from povl.errors import PovlInputError
from povl.features import (
    EXISTS_COLUMNS,
    FEATURE_VERSION,
    N_FEATURES,
    FeatureConfig,
    build_scenes,
    compute_features,
    make_batch,
    sample_index,
)
from povl.models import (
    MODEL_PRESETS,
    POVL,
    KinematicPredictor,
    ModelConfig,
    bivariate_nll,
    constant_velocity,
    load_checkpoint,
    require_matching_features,
    save_checkpoint,
)
from tests.scenes import recording_from_vehicles


def random_observation(batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``(batch, 15, 38)`` random features whose existence flags are 0 or 1."""
    obs = torch.randn(batch, 15, N_FEATURES, generator=generator)
    obs[..., list(EXISTS_COLUMNS)] = (obs[..., list(EXISTS_COLUMNS)] > 0).float()
    return obs


def test_paper_preset_has_the_specified_architecture() -> None:
    model = POVL(MODEL_PRESETS["paper"])
    assert len(model.encoder.layers) == 2 and len(model.decoder.layers) == 2
    for layer in [*model.encoder.layers, *model.decoder.layers]:
        assert layer.self_attn.embed_dim == 512 and layer.self_attn.num_heads == 8
        assert layer.linear1.out_features == 128 and layer.linear2.in_features == 128
        assert layer.dropout.p == 0.1
    assert model.input_projection.in_features == N_FEATURES and model.input_projection.out_features == 512
    assert model.head[-1].out_features == 5 and model.queries.shape == (25, 512)
    paper_head = POVL(dataclasses.replace(MODEL_PRESETS["paper"], prior="none", existence_flags=False,
                                          state_to_head=False))
    assert paper_head.input_projection.in_features == 28 and paper_head.head.out_features == 5


@pytest.mark.parametrize("decoder", ["one_pass", "autoregressive"])
def test_padded_steps_change_nothing(decoder: str) -> None:
    torch.manual_seed(0)
    model = POVL(ModelConfig(d_model=32, n_heads=4, feed_forward=64, decoder=decoder)).eval()
    obs = random_observation(6)
    lengths = torch.tensor([2, 3, 7, 10, 14, 15])
    mask = torch.arange(15)[None, :] < (15 - lengths)[:, None]
    garbage = obs.clone()
    garbage[mask] = torch.randn(int(mask.sum()), N_FEATURES) * 1e3
    with torch.inference_mode():
        a, b = model(obs.masked_fill(mask[..., None], 0.0), mask), model(garbage, mask)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert a.shape == (6, 25, 5) and (a[..., 2:4] > 0).all() and (a[..., 4].abs() < 1).all()


def test_nll_equals_the_bivariate_gaussian_log_density() -> None:
    mu, sigma, rho = np.array([1.0, 2.0]), np.array([2.0, 0.5]), 0.3
    cov = np.array([[sigma[0] ** 2, rho * sigma[0] * sigma[1]], [rho * sigma[0] * sigma[1], sigma[1] ** 2]])
    target = np.array([2.0, 1.5])
    expected = -multivariate_normal(mu, cov).logpdf(target)
    params = torch.tensor([[[1.0, 2.0, 2.0, 0.5, 0.3]]], dtype=torch.float64)
    nll = bivariate_nll(params, torch.tensor(target[None, None], dtype=torch.float64))
    assert float(nll) == pytest.approx(expected, rel=1e-12)
    # by hand: log(2 pi) + log(1) + 0.5 log(0.91) + 0.5 * (0.25 + 1 + 0.3) / 0.91
    assert float(nll) == pytest.approx(np.log(2 * np.pi) + 0.5 * np.log(0.91) + 0.5 * 1.55 / 0.91, rel=1e-12)


def test_constant_velocity_predicts_a_straight_constant_speed_vehicle_exactly() -> None:
    road = HighdRoad({2: np.array([0.0, 3.5, 7.0])})
    frames = np.arange(0, 250)
    vehicles = [dict(x=10.0 + 22.0 * f / 25.0, y=1.75, vx=22.0, vy=0.0) for f in frames]
    recording = recording_from_vehicles(vehicles, road)
    recording.tracks["track_id"] = 1  # one vehicle, 250 frames
    recording.tracks["frame"] = frames
    recording = dataclasses.replace(recording, track_meta=recording.track_meta.iloc[:1])
    config = FeatureConfig()
    scene = build_scenes(recording, config)[0]
    rows, lengths = sample_index(scene.segment, config)
    assert len(rows) > 0
    frenet = np.stack([scene.s_main, scene.d_main, scene.s_slip, scene.d_slip], axis=1)
    batch = make_batch(compute_features(scene, config), frenet, scene.path, rows, lengths.astype(np.int64), config)
    prediction = KinematicPredictor("cv", 25, 0.2).predict(batch)
    np.testing.assert_allclose(prediction.mean, batch.future, atol=1e-4)
    np.testing.assert_allclose(batch.future[0, -1], [22.0 * 5.0, 0.0], atol=1e-4)


def test_checkpoint_round_trip_without_pickle(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = POVL(MODEL_PRESETS["tiny"])
    save_checkpoint(tmp_path / "ckpt", model, {"note": "test"})

    def refuse(*args, **kwargs):
        raise AssertionError("a checkpoint must never be unpickled")

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "Unpickler", refuse)
    loaded, meta = load_checkpoint(tmp_path / "ckpt")
    assert meta["note"] == "test" and meta["model"] == MODEL_PRESETS["tiny"].to_json()
    for (name, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        torch.testing.assert_close(a, b, msg=name)


@pytest.mark.parametrize("damage", ["garbage", "truncate", "meta"])
def test_corrupt_checkpoint_is_a_clear_error(tmp_path: Path, damage: str) -> None:
    save_checkpoint(tmp_path / "ckpt", POVL(MODEL_PRESETS["tiny"]), {})
    weights = tmp_path / "ckpt" / "model.safetensors"
    if damage == "garbage":
        weights.write_bytes(b"\x00not a safetensors file" * 10)
    elif damage == "truncate":
        weights.write_bytes(weights.read_bytes()[:100])
    else:
        (tmp_path / "ckpt" / "config.json").write_text("{not json")
    with pytest.raises(PovlInputError) as info:
        load_checkpoint(tmp_path / "ckpt")
    assert "\n" not in str(info.value) and "ckpt" in str(info.value)


def test_cached_autoregressive_decoding_equals_teacher_forcing_on_its_own_output() -> None:
    torch.manual_seed(1)
    model = POVL(ModelConfig(d_model=32, n_heads=4, feed_forward=64, decoder="autoregressive")).eval()
    model.target_scale.copy_(torch.rand(25, 2) + 0.5)
    for layer in (model.head[-1],):  # a trained-looking head: the residual is not zero
        torch.nn.init.normal_(layer.weight, std=0.3)
    obs = random_observation(5)
    mask = torch.arange(15)[None, :] < torch.tensor([13, 10, 5, 0, 12])[:, None]
    with torch.inference_mode():
        generated = model(obs, mask)  # key/value-cached, one token per step
        forced = model(obs, mask, future=generated[..., :2])  # all steps at once, fed its own means
    torch.testing.assert_close(generated, forced, rtol=1e-4, atol=1e-5)


def test_prediction_maps_onto_the_road_in_cartesian_coordinates() -> None:
    from povl.features import Batch
    from povl.models import Prediction
    from povl.road import ReferencePath, RoadModel

    # a road heading north (+y): Frenet s along +y, d towards -x
    path = ReferencePath([[0.0, -100.0], [0.0, 100.0]], s_origin=100.0)
    road = RoadModel(path, np.array([-100.0, 100.0]), np.zeros((2, 2)))
    mean = np.zeros((1, 25, 2))
    mean[0, :, 0] = np.arange(1, 26)  # 1 m a step along the road
    cov = np.zeros((1, 25, 2, 2))
    cov[..., 0, 0], cov[..., 1, 1] = 4.0, 0.25  # long along the road, narrow across
    batch = Batch(np.zeros((1, 15, N_FEATURES), np.float32), np.zeros((1, 15), bool), np.array([2]),
                  np.zeros((1, 25, 2), np.float32), np.array([[10.0, 1.0]]), np.zeros(1, np.int8))
    xy, cov_xy = Prediction(mean, cov).cartesian(batch, np.zeros(1, np.int64), {0: road})
    np.testing.assert_allclose(xy[0, -1], [-1.0, 35.0], atol=1e-9)
    np.testing.assert_allclose(cov_xy[0, 0], [[0.25, 0.0], [0.0, 4.0]], atol=1e-9)


@pytest.mark.parametrize("decoder", ["one_pass", "autoregressive"])
def test_an_untrained_model_predicts_exactly_the_constant_velocity_prior(decoder: str) -> None:
    torch.manual_seed(3)
    model = POVL(ModelConfig(d_model=32, n_heads=4, feed_forward=64, decoder=decoder)).eval()
    model.target_scale.copy_(torch.rand(25, 2) * 5 + 0.5)
    obs = random_observation(8)
    obs[:, -1, 2] = torch.linspace(0.0, 35.0, 8)  # longitudinal speeds from standstill to 35 m/s
    mask = torch.arange(15)[None, :] < torch.tensor([13, 0, 5, 10, 12, 1, 7, 3])[:, None]
    with torch.inference_mode():
        params = model(obs.masked_fill(mask[..., None], 0.0), mask)
    expected = constant_velocity(obs.numpy(), 25, 0.2)
    np.testing.assert_allclose(params[..., :2].numpy(), expected, rtol=1e-6, atol=1e-5)
    assert (params[..., 2:4] > 0).all()


def test_ghost_positions_reach_the_model_only_through_their_flags() -> None:
    torch.manual_seed(4)
    model = POVL(ModelConfig(d_model=32, n_heads=4, feed_forward=64)).eval()
    torch.nn.init.normal_(model.head[-1].weight, std=0.3)
    obs = random_observation(6)
    mask = torch.zeros(6, 15, dtype=torch.bool)
    moved = obs.clone()
    for slot, flag in enumerate(EXISTS_COLUMNS):  # ghosts moved anywhere: nothing changes
        ghost = moved[..., flag] == 0
        moved[..., 5 + 2 * slot][ghost] = 1e3 * (slot + 1)
        moved[..., 6 + 2 * slot][ghost] = -7.0
    real = obs.clone()
    real[:, -1, 5] += 10.0  # a real preceding vehicle moved 10 m: the forecast changes
    real[:, -1, EXISTS_COLUMNS[0]] = 1.0
    with torch.inference_mode():
        base, same, other = model(obs, mask), model(moved, mask), model(real, mask)
    torch.testing.assert_close(base, same)
    assert not torch.allclose(base, other)


def test_a_checkpoint_refuses_features_of_another_version(tmp_path: Path) -> None:
    save_checkpoint(tmp_path / "ckpt", POVL(MODEL_PRESETS["tiny"]), {"features": FeatureConfig().to_json()})
    _, meta = load_checkpoint(tmp_path / "ckpt")
    assert meta["feature_version"] == FEATURE_VERSION
    manifest = {"feature_version": FEATURE_VERSION, "config": FeatureConfig().to_json()}
    require_matching_features(meta, manifest, tmp_path / "ckpt")
    with pytest.raises(PovlInputError, match="feature version") as info:
        require_matching_features(meta, {**manifest, "feature_version": 1}, tmp_path / "ckpt")
    assert "\n" not in str(info.value)
    other = {**manifest, "config": FeatureConfig(perception_range_m=100.0).to_json()}
    with pytest.raises(PovlInputError, match="perception_range_m"):
        require_matching_features(meta, other, tmp_path / "ckpt")
    # a checkpoint written before the flags existed (feature version 1) does not load at all
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    del config["feature_version"]
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(config))
    with pytest.raises(PovlInputError, match="feature version 1"):
        load_checkpoint(tmp_path / "ckpt")


def test_warm_up_then_cosine_decay() -> None:
    from povl.models import TrainConfig

    config = TrainConfig(learning_rate=1e-3, schedule="warmup_cosine", warmup_iterations=100,
                         max_iterations=1100, final_lr_ratio=0.1)
    rates = np.array([config.learning_rate_at(i) for i in range(1100)])
    assert rates[0] == pytest.approx(1e-5) and rates[99] == pytest.approx(1e-3)
    assert np.all(np.diff(rates[:100]) > 0) and np.all(np.diff(rates[100:]) <= 0)
    assert rates[600] == pytest.approx(0.55e-3, rel=1e-3) and rates[-1] == pytest.approx(1e-4, rel=1e-2)
    assert TrainConfig().learning_rate_at(5000) == TrainConfig().learning_rate  # the paper's: constant
