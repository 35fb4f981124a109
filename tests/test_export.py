"""ONNX export, the ONNX Runtime predictor and the precomputed-constant model (FastPOVL)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from povl.errors import PovlInputError
from povl.features import Batch, FeatureConfig, make_batch, open_prepared
from povl.models import POVL, ModelConfig, NeuralPredictor, load_checkpoint
from povl.models.export import OnnxPredictor, _calibration_inputs, example_inputs, export_onnx, onnx_metadata
from povl.models.fast import FastPOVL

SAMPLES = 300


@pytest.fixture(scope="module")
def small(small_checkpoint: Path) -> tuple[POVL, dict]:
    model, meta = load_checkpoint(small_checkpoint)
    return model.eval(), meta


@pytest.fixture(scope="module")
def real_batch(short_prepared: Path) -> Batch:
    """``SAMPLES`` seeded test-split samples of the short simulation (observation lengths 2..15)."""
    manifest, recordings = open_prepared(short_prepared)
    config = FeatureConfig.from_json(manifest["config"])
    rec = next(r for r in recordings if r.split == "test")
    chosen = np.sort(np.random.default_rng(3).choice(len(rec.arrays["sample_row"]), SAMPLES, replace=False))
    rows = np.asarray(rec.arrays["sample_row"][chosen])
    lengths = np.asarray(rec.arrays["sample_len"][chosen]).astype(np.int64)
    return make_batch(rec.arrays["features"], rec.arrays["frenet"], rec.arrays["path"], rows, lengths, config)


@pytest.fixture(scope="module")
def exported(small: tuple[POVL, dict], real_batch: Batch, tmp_path_factory: pytest.TempPathFactory
             ) -> dict[str, tuple[Path, dict]]:
    model, meta = small
    folder = tmp_path_factory.mktemp("onnx")
    calibration = (real_batch.observation, real_batch.padding_mask)
    return {precision: (folder / f"small_{precision}.onnx",
                        export_onnx(model, meta, folder / f"small_{precision}.onnx", precision, calibration))
            for precision in ("fp32", "int8")}


def reference(model: POVL, batch: Batch) -> np.ndarray:
    """``(B, H, 5)`` of :meth:`POVL.forward` in eval mode."""
    with torch.inference_mode():
        return model.eval()(torch.from_numpy(batch.observation), torch.from_numpy(batch.padding_mask)).numpy()


def test_real_batch_has_mixed_observation_lengths(real_batch: Batch) -> None:
    assert real_batch.observation.shape == (SAMPLES, 15, 38)
    assert real_batch.observation_length.min() == 2 and real_batch.observation_length.max() == 15


def test_fp32_export_equals_pytorch_within_a_centimetre(small, real_batch: Batch, exported) -> None:
    model, _ = small
    path, info = exported["fp32"]
    params = OnnxPredictor(path, threads=1).params(real_batch.observation, real_batch.padding_mask)
    expected = reference(model, real_batch)
    assert params.shape == expected.shape == (SAMPLES, 25, 5)
    assert np.abs(params[..., :2] - expected[..., :2]).max() < 0.01  # means [m]
    assert np.abs(params[..., 2:4] - expected[..., 2:4]).max() < 0.01  # standard deviations [m]
    assert np.abs(params[..., 4] - expected[..., 4]).max() < 1e-3  # correlation
    assert info["fp32_max_deviation_m"] < 1e-3 and info["decoder"] == "one_pass"


def test_onnx_predictor_is_a_predictor_like_the_neural_one(small, real_batch: Batch, exported) -> None:
    model, _ = small
    onnx_prediction = OnnxPredictor(exported["fp32"][0], name="onnx", batch_size=128).predict(real_batch)
    torch_prediction = NeuralPredictor(model).predict(real_batch)
    assert onnx_prediction.mean.shape == (SAMPLES, 25, 2) and onnx_prediction.cov.shape == (SAMPLES, 25, 2, 2)
    np.testing.assert_allclose(onnx_prediction.mean, torch_prediction.mean, atol=0.01)
    np.testing.assert_allclose(onnx_prediction.cov, torch_prediction.cov, atol=1e-3, rtol=1e-3)


def test_batch_axis_is_dynamic(small, real_batch: Batch, exported) -> None:
    predictor = OnnxPredictor(exported["fp32"][0])
    whole = predictor.params(real_batch.observation, real_batch.padding_mask)
    one = predictor.params(real_batch.observation[:1], real_batch.padding_mask[:1])
    np.testing.assert_allclose(one, whole[:1], atol=1e-5)
    assert predictor.params(real_batch.observation[:0], real_batch.padding_mask[:0]).shape == (0, 25, 5)
    with pytest.raises(PovlInputError, match="expected"):
        predictor.params(real_batch.observation[:, :, :28], real_batch.padding_mask)


def test_precomputed_constants_reproduce_forward(small, real_batch: Batch) -> None:
    model, _ = small
    with torch.inference_mode():
        fast = FastPOVL(model)(torch.from_numpy(real_batch.observation), torch.from_numpy(real_batch.padding_mask))
    expected = reference(model, real_batch)
    assert np.abs(fast.numpy()[..., :2] - expected[..., :2]).max() < 1e-4  # [m]
    np.testing.assert_allclose(fast.numpy()[..., 2:], expected[..., 2:], atol=1e-4)


@pytest.mark.parametrize("changes", [
    {"decoder_layers": 2, "encoder_layers": 1},  # the later decoder layers run in full
    {"prior": "none", "existence_flags": False, "state_to_head": False},  # the paper's head
])
def test_precomputed_constants_reproduce_forward_in_other_configurations(changes: dict) -> None:
    torch.manual_seed(5)
    model = POVL(dataclasses.replace(ModelConfig(d_model=32, n_heads=4, feed_forward=64), **changes)).eval()
    last = model.head[-1] if isinstance(model.head, torch.nn.Sequential) else model.head
    torch.nn.init.normal_(last.weight, std=0.3)  # means that depend on the network
    obs, mask = example_inputs(model, 40, seed=2)
    with torch.inference_mode():
        np.testing.assert_allclose(FastPOVL(model)(obs, mask).numpy(), model(obs, mask).numpy(), atol=1e-4)


def test_bfloat16_stays_close_on_real_samples(small, real_batch: Batch) -> None:
    model, _ = small
    with torch.inference_mode():
        params = FastPOVL(model, torch.bfloat16)(torch.from_numpy(real_batch.observation),
                                                 torch.from_numpy(real_batch.padding_mask)).numpy()
    error = np.linalg.norm(params[..., :2] - reference(model, real_batch)[..., :2], axis=-1)
    # bfloat16 keeps 8 significant bits, ~0.4 % per rounding; on 20,000 samples of the default
    # benchmark's test split the means moved by 2.5 cm on average (1 m at worst) and the 5-s RMSE
    # by 0.02 %; the bound is 4x that
    assert params.dtype == np.float32 and np.isfinite(params).all()
    assert error.mean() < 0.1


def test_fast_povl_refuses_the_autoregressive_decoder() -> None:
    with pytest.raises(PovlInputError, match="one-pass"):
        FastPOVL(POVL(ModelConfig(d_model=16, n_heads=2, decoder="autoregressive")))


def test_int8_export_predicts_finite_values_close_to_fp32(real_batch: Batch, exported) -> None:
    (fp32_path, _), (int8_path, info) = exported["fp32"], exported["int8"]
    fp32 = OnnxPredictor(fp32_path).params(real_batch.observation, real_batch.padding_mask)
    int8 = OnnxPredictor(int8_path).params(real_batch.observation, real_batch.padding_mask)
    assert np.isfinite(int8).all() and (int8[..., 2:4] > 0).all() and (np.abs(int8[..., 4]) < 1).all()
    error = np.linalg.norm(int8[..., :2] - fp32[..., :2], axis=-1)
    # per-tensor int8 keeps ~1/127 of each activation's range (over the whole batch) through ~10
    # products, and the residual over constant velocity is scaled by up to 8 m at 5 s: centimetres
    # on average, metres at worst. On 20,000 samples of the default benchmark's test split the means
    # moved by 10 cm on average (0.6 cm over the first second) and the 5-s RMSE by +0.5 %; the
    # bounds are 3x that.
    assert error.mean() < 0.3 and error[:, :5].mean() < 0.02  # [m], over all steps / the first second
    assert info["int8_mean_deviation_m"] == pytest.approx(error.mean(), rel=0.05, abs=1e-3)
    assert int8_path.stat().st_size < 0.7 * fp32_path.stat().st_size  # int8 weights


def test_calibration_masks_are_the_all_zero_steps(real_batch: Batch) -> None:
    obs, mask = _calibration_inputs(real_batch.observation)
    np.testing.assert_array_equal(mask, real_batch.padding_mask)
    assert obs.dtype == np.float32


def test_metadata_round_trips(small, exported) -> None:
    _, meta = small
    for precision, (path, _) in exported.items():
        assert onnx_metadata(path) == meta
        predictor = OnnxPredictor(path)
        assert predictor.meta == meta and predictor.precision == precision and predictor.decoder == "one_pass"
        assert ModelConfig.from_json(predictor.meta["model"]) == ModelConfig.from_json(meta["model"])


def test_export_writes_one_file_atomically(tmp_path: Path) -> None:
    model = POVL(ModelConfig(d_model=16, n_heads=2, encoder_layers=1, decoder_layers=1, feed_forward=32))
    meta = {"model": model.config.to_json(), "feature_version": 2, "note": "tiny"}
    target = tmp_path / "model.onnx"
    target.write_bytes(b"an older file")
    export_onnx(model, meta, target)
    assert [p.name for p in tmp_path.iterdir()] == ["model.onnx"]  # no external data, no temporaries
    assert onnx_metadata(target) == meta
    with pytest.raises(PovlInputError, match="precision"):
        export_onnx(model, meta, tmp_path / "other.onnx", precision="int4")
    with pytest.raises(PovlInputError, match="calibration"):
        export_onnx(model, meta, tmp_path / "other.onnx", precision="int8", calibration=np.zeros((3, 15)))
    assert not (tmp_path / "other.onnx").exists()


def foreign_model(path: Path) -> Path:
    """A valid ONNX model that is not POVL's: ``y = x``."""
    x = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])
    y = onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])
    graph = onnx.helper.make_graph([onnx.helper.make_node("Identity", ["x"], ["y"])], "identity", [x], [y])
    onnx.save(onnx.helper.make_model(graph), path)
    return path


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "foreign", "missing", "bad_meta"])
def test_corrupt_or_foreign_onnx_is_a_one_line_error(damage: str, exported, tmp_path: Path) -> None:
    good = exported["fp32"][0]
    path = tmp_path / "model.onnx"
    if damage == "garbage":
        path.write_bytes(b"\x00\xffnot an onnx file" * 50)
    elif damage == "truncated":
        path.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "foreign":
        foreign_model(path)
    elif damage == "bad_meta":
        proto = onnx.load(good)
        next(p for p in proto.metadata_props if p.key == "povl.checkpoint").value = "{not json"
        onnx.save(proto, path)
    for load in (onnx_metadata, OnnxPredictor):
        with pytest.raises(PovlInputError) as info:
            load(path)
        assert "\n" not in str(info.value) and "model.onnx" in str(info.value)


def test_autoregressive_decoder_exports_and_matches(tmp_path: Path) -> None:
    # the cached generation unrolls over the horizon; a short one keeps the export quick
    torch.manual_seed(7)
    config = ModelConfig(d_model=16, n_heads=2, encoder_layers=1, decoder_layers=1, feed_forward=32,
                         decoder="autoregressive", horizon=3)
    model = POVL(config).eval()
    model.target_scale.copy_(torch.rand(3, 2) + 0.5)
    torch.nn.init.normal_(model.head[-1].weight, std=0.3)
    meta = {"model": config.to_json(), "feature_version": 2}
    info = export_onnx(model, meta, tmp_path / "ar.onnx")
    predictor = OnnxPredictor(tmp_path / "ar.onnx")
    obs, mask = example_inputs(model, 33, seed=4)
    with torch.inference_mode():
        expected = model(obs, mask).numpy()
    params = predictor.params(obs.numpy(), mask.numpy())
    assert info["decoder"] == predictor.decoder == "autoregressive" and params.shape == (33, 3, 5)
    np.testing.assert_allclose(params, expected, atol=1e-4)
