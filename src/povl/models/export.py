"""POVL as an ONNX model, and a predictor that runs it with ONNX Runtime on the CPU.

The exported graph has inputs ``observation`` float32 ``(B, 15, 38)`` (raw features) and
``padding_mask`` bool ``(B, 15)`` (True where a step is padding) and the output ``params`` float32
``(B, 25, 5)`` (mu_s, mu_d [m], sigma_s, sigma_d [m], rho), exactly as :meth:`POVL.forward` in eval
mode; a K-mode model's graph also has ``modes`` ``(B, K, 25, 5)`` and ``mode_log_prob`` ``(B, K)``
(:meth:`POVL.forecast_and_modes`); the batch axis is dynamic. The one-pass decoder is exported as :class:`FastPOVL` (its
input-independent part precomputed), the autoregressive one as :meth:`POVL._generate` with its
key/value cache, unrolled over the horizon (a graph 25 steps long: the export takes minutes, not
seconds). The checkpoint's metadata (configuration, feature version, normalisation) travels in the
model's ``metadata_props`` as JSON.

``int8``: ONNX Runtime's dynamic quantisation of the weights' matrix products (int8 weights,
per tensor; activations quantised per call, u8 x s8 products on VNNI/AMX). The attention products
and the narrow layers at both ends stay float32 (:func:`weight_products`). Static quantisation
(activation scales calibrated on training samples) was measured too and was less accurate at no
gain in speed, so calibration samples, where given, only measure the int8 error.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import logging
import os
import tempfile
import warnings
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from google.protobuf.message import DecodeError
from numpy.typing import NDArray
from onnxruntime.capi import onnxruntime_pybind11_state as ort_state
from torch import Tensor, nn

from povl.atomic import atomic_path
from povl.errors import PovlInputError
from povl.features.config import EXISTS_COLUMNS, FEATURE_VERSION
from povl.features.samples import Batch
from povl.models.fast import FastPOVL
from povl.models.povl import POVL
from povl.models.predictor import Prediction, covariance

INPUTS = ("observation", "padding_mask")
OUTPUT = "params"
MODE_OUTPUTS = ("modes", "mode_log_prob")  # a K-mode model's further outputs
PRECISIONS = ("fp32", "int8")
META_KEY = "povl.checkpoint"  # the checkpoint's metadata, JSON
PRECISION_KEY = "povl.precision"
DECODER_KEY = "povl.decoder"
FORMAT_KEY = "povl.onnx_format"
FORMAT = "1"
CHECK_SAMPLES = 64
CHUNK = 4096
FP32_TOLERANCE_M = 1e-3  # largest distance [m] of the exported fp32 means from PyTorch's at export
PROBABILITY_TOLERANCE = 1e-4  # largest difference of the exported fp32 mode probabilities from PyTorch's
_ORT_ERRORS = (ort_state.Fail, ort_state.InvalidArgument, ort_state.InvalidGraph, ort_state.InvalidProtobuf,
               ort_state.NoSuchFile, ort_state.NotImplemented, ort_state.RuntimeException, RuntimeError, OSError)


class _Generate(nn.Module):
    """The autoregressive :class:`POVL` without teacher forcing: ``forward(observation, padding_mask)``."""

    def __init__(self, model: POVL) -> None:
        super().__init__()
        self.model = copy.deepcopy(model).eval().requires_grad_(False)

    def forward(self, observation: Tensor, padding_mask: Tensor) -> Tensor:
        return self.model(observation, padding_mask)


class _WithModes(nn.Module):
    """A K-mode model's forecast, modes and their log-probabilities: ``forward(observation, padding_mask)``."""

    def __init__(self, model: POVL) -> None:
        super().__init__()
        self.inner: nn.Module = (FastPOVL(model) if model.config.decoder == "one_pass"
                                 else copy.deepcopy(model).eval().requires_grad_(False))

    def forward(self, observation: Tensor, padding_mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return self.inner.forecast_and_modes(observation, padding_mask)


def inference_module(model: POVL) -> nn.Module:
    """What is exported: :class:`FastPOVL` for the one-pass decoder, the cached generation otherwise
    (for a K-mode model either with its modes as further outputs)."""
    if model.config.modes > 1:
        return _WithModes(model)
    return FastPOVL(model) if model.config.decoder == "one_pass" else _Generate(model)


def output_names(modes: int) -> list[str]:
    """The graph's outputs for a model of ``modes`` modes."""
    return [OUTPUT, *MODE_OUTPUTS] if modes > 1 else [OUTPUT]


def example_inputs(model: POVL, batch: int, seed: int = 0) -> tuple[Tensor, Tensor]:
    """Plausible inputs: features drawn around the model's normalisation statistics, existence flags
    0 or 1, observation lengths 2..15 (padded steps zero).

    Returns ``observation`` ``(batch, T, n_features)`` float32 and ``padding_mask`` ``(batch, T)`` bool.
    """
    config = model.config
    generator = torch.Generator().manual_seed(seed)
    steps = config.max_observation
    obs = torch.randn(batch, steps, config.n_features, generator=generator)
    n = model.n_inputs
    obs[..., :n] = obs[..., :n] * model.feature_std + model.feature_mean
    flags = list(EXISTS_COLUMNS)
    obs[..., flags] = (torch.rand(batch, 1, len(flags), generator=generator) < 0.7).float().expand(-1, steps, -1)
    lengths = torch.randint(2, steps + 1, (batch,), generator=generator)
    mask = torch.arange(steps)[None, :] < (steps - lengths)[:, None]
    return obs.masked_fill(mask[..., None], 0.0), mask


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence the exporter's and the quantiser's progress lines, warnings and log messages."""
    previous = logging.root.manager.disable
    logging.disable(logging.WARNING)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        logging.disable(previous)


def _to_onnx(module: nn.Module, example: tuple[Tensor, Tensor], outputs: list[str]) -> onnx.ModelProto:
    """Export with ``torch.onnx`` (``torch.export`` + onnxscript), the batch axis dynamic."""
    batch = torch.export.Dim("batch", min=1)
    with _quiet(), torch.no_grad():
        program = torch.onnx.export(
            module, example, dynamo=True, input_names=list(INPUTS), output_names=outputs,
            dynamic_shapes=({0: batch}, {0: batch}), verbose=False,
        )
    return program.model_proto


def weight_products(proto: onnx.ModelProto, narrow: int) -> list[str]:
    """Names of the ``MatMul`` / ``Gemm`` nodes that multiply by a stored weight whose both sides are
    wider than ``narrow``.

    With ``narrow = n_features`` that leaves out the products of two activations (attention) and
    the narrow layers at the ends (the input projections of the normalised features, the head's
    output layer): under 1 % of the multiply-adds, most of int8's error.
    """
    weights = {tensor.name: tuple(tensor.dims) for tensor in proto.graph.initializer}
    return [node.name for node in proto.graph.node if node.op_type in ("MatMul", "Gemm")
            and any(name in weights and min(weights[name]) > narrow for name in node.input)]


def _quantize(proto: onnx.ModelProto, folder: Path, narrow: int) -> onnx.ModelProto:
    """Dynamic int8 quantisation (per-tensor int8 weights) of :func:`weight_products`."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    source, target = folder / "fp32.onnx", folder / "int8.onnx"
    onnx.save(proto, source)
    with _quiet():
        quantize_dynamic(source, target, op_types_to_quantize=["MatMul", "Gemm"],
                         nodes_to_quantize=weight_products(proto, narrow), weight_type=QuantType.QInt8)
    return onnx.load(target)


def _set_metadata(proto: onnx.ModelProto, meta: dict[str, Any], precision: str, decoder: str) -> None:
    props = {META_KEY: json.dumps(meta, sort_keys=True), PRECISION_KEY: precision, DECODER_KEY: decoder,
             FORMAT_KEY: FORMAT}
    del proto.metadata_props[:]
    for key, value in props.items():
        proto.metadata_props.add(key=key, value=value)


def _session(source: str | bytes, threads: int | None) -> ort.InferenceSession:
    """A CPU session, graph optimisation ALL but for the SkipLayerNormalization fusion (slower here:
    its fused kernel took longer than LayerNormalization and Add on an AVX-512 Xeon, ORT 1.32)."""
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3
    # idle worker threads sleep instead of spinning: spinning ones take the cores from PyTorch and
    # the MPC solver that run in the same process between predictions
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if threads is not None:
        options.intra_op_num_threads = threads
    return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"],
                                disabled_optimizers=["SkipLayerNormFusion"])


def _mean_deviation(proto: onnx.ModelProto, model: POVL, obs: np.ndarray, mask: np.ndarray
                    ) -> tuple[NDArray[np.float32], float]:
    """``(N, H)`` distance [m] between the graph's and :meth:`POVL.forward`'s predicted means (a K-mode
    model: the largest over the forecast and its modes), and the largest difference of the modes'
    probabilities (0 for one mode)."""
    session = _session(proto.SerializeToString(), None)
    reference = copy.deepcopy(model).eval()
    names = output_names(model.config.modes)
    out, probability = [], 0.0
    for i in range(0, len(obs), CHUNK):
        o, m = np.ascontiguousarray(obs[i : i + CHUNK], np.float32), np.ascontiguousarray(mask[i : i + CHUNK], bool)
        got = session.run(names, {INPUTS[0]: o, INPUTS[1]: m})
        with torch.inference_mode():
            expected = [x.numpy() for x in reference.forecast_and_modes(torch.from_numpy(o), torch.from_numpy(m))]
        error = np.linalg.norm(got[0][..., :2] - expected[0][..., :2], axis=-1)
        if len(names) > 1:
            error = np.maximum(error, np.linalg.norm(got[1][..., :2] - expected[1][..., :2], axis=-1).max(axis=1))
            probability = max(probability, float(np.abs(np.exp(got[2]) - np.exp(expected[2])).max()))
        out.append(error)
    return np.concatenate(out), probability


def _calibration_inputs(calibration: np.ndarray | tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``(observation (N, T, F), padding_mask (N, T))``; a bare observation array's padded steps are its
    all-zero rows (a real step never is: its lane width is positive)."""
    if isinstance(calibration, tuple):
        obs, mask = calibration
    else:
        obs = calibration
        mask = ~np.any(np.asarray(obs) != 0, axis=-1)
    obs, mask = np.asarray(obs, np.float32), np.asarray(mask, bool)
    if obs.ndim != 3 or mask.shape != obs.shape[:2] or len(obs) == 0:
        raise PovlInputError(f"calibration: observations (N, T, F) and masks (N, T) expected, got "
                             f"{obs.shape} and {mask.shape}")
    return obs, mask


def _write_atomic(proto: onnx.ModelProto, path: Path) -> None:
    """Save ``proto`` as one self-contained file, via a temporary file beside ``path``."""
    with atomic_path(path) as tmp:
        onnx.save(proto, str(tmp))


def export_onnx(model: POVL, meta: dict[str, Any], path: Path, precision: str = "fp32",
                calibration: np.ndarray | tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, Any]:
    """Export ``model`` (eval mode) to the ONNX file ``path``, written atomically.

    Args:
        model: a trained network (not changed).
        meta: the checkpoint's metadata from :func:`~povl.models.load_checkpoint`; stored as JSON.
        path: the ``.onnx`` file to write (one file, weights included).
        precision: ``fp32`` or ``int8`` (dynamic quantisation of the weights' matrix products).
        calibration: real observations ``(N, T, 38)`` (training samples), with or without their
            padding masks ``(N, T)`` as a tuple. Dynamic quantisation needs no calibration (the
            activations are scaled per call), so with ``int8`` they measure its error instead:
            ``int8_mean_deviation_m`` and ``int8_max_deviation_m`` in the result.

    Returns:
        ``{"path", "precision", "decoder", "bytes", "fp32_max_deviation_m"}`` (and the int8 figures
        above): the largest distance [m] between the fp32 graph's predicted means and PyTorch's on
        :func:`example_inputs`, checked before anything is written.

    Raises:
        PovlInputError: an unknown precision, a model that does not export, a graph that does not
        match PyTorch, malformed calibration arrays.
    """
    if precision not in PRECISIONS:
        raise PovlInputError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    path = Path(path)
    samples = None if calibration is None else _calibration_inputs(calibration)
    module = inference_module(model)
    try:
        proto = _to_onnx(module, example_inputs(model, 2), output_names(model.config.modes))
    except Exception as exc:  # the exporter raises many kinds; the user gets one line
        raise PovlInputError(f"the {model.config.decoder} model does not export to ONNX "
                             f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    obs, mask = example_inputs(model, CHECK_SAMPLES, seed=1)
    distances, probability = _mean_deviation(proto, model, obs.numpy(), mask.numpy())
    deviation = float(distances.max())
    if not (deviation <= FP32_TOLERANCE_M and probability <= PROBABILITY_TOLERANCE):
        raise PovlInputError(f"the exported {model.config.decoder} model does not match PyTorch "
                             f"(means differ by up to {deviation:.3g} m, mode probabilities by {probability:.3g})")
    info: dict[str, Any] = {"precision": precision, "decoder": model.config.decoder, "fp32_max_deviation_m": deviation}
    if precision == "int8":
        with tempfile.TemporaryDirectory(prefix="povl-int8-") as folder:
            proto = _quantize(proto, Path(folder), model.config.n_features)
        if samples is not None:
            error, _ = _mean_deviation(proto, model, *samples)
            info |= {"int8_mean_deviation_m": float(error.mean()), "int8_max_deviation_m": float(error.max())}
    _set_metadata(proto, meta, precision, model.config.decoder)
    _write_atomic(proto, path)
    return {"path": str(path), **info, "bytes": path.stat().st_size}


def _parse_metadata(props: dict[str, str], path: Path) -> dict[str, Any]:
    """The checkpoint metadata out of a model's ``metadata_props``; anything else is a clear error."""
    if props.get(FORMAT_KEY) != FORMAT or META_KEY not in props:
        raise PovlInputError(f"{path}: not a POVL ONNX model (no POVL metadata)")
    try:
        meta = json.loads(props[META_KEY])
    except json.JSONDecodeError as exc:
        raise PovlInputError(f"{path}: unreadable POVL metadata ({exc})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("model"), dict):
        raise PovlInputError(f"{path}: POVL metadata without a model configuration")
    version = meta.get("feature_version", 1)
    if version != FEATURE_VERSION:
        raise PovlInputError(f"{path}: trained on feature version {version}, this povl uses {FEATURE_VERSION}")
    return meta


def _read_proto(path: Path) -> onnx.ModelProto:
    try:
        return onnx.load(path, load_external_data=False)
    except FileNotFoundError:
        raise PovlInputError(f"{path}: no such ONNX file") from None
    except (DecodeError, OSError, ValueError, RuntimeError) as exc:
        raise PovlInputError(f"{path}: corrupt ONNX file ({type(exc).__name__})") from None


def onnx_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The checkpoint metadata (the ``meta`` of :func:`~povl.models.load_checkpoint`) stored in a POVL
    ONNX file; a missing, corrupt or foreign file is a one-line :class:`PovlInputError`."""
    path = Path(path)
    return _parse_metadata({p.key: p.value for p in _read_proto(path).metadata_props}, path)


class OnnxPredictor:
    """An exported POVL behind the :class:`~povl.models.Predictor` interface, run by ONNX Runtime (CPU).

    Args:
        path: a file written by :func:`export_onnx`.
        name: the predictor's name in tables.
        threads: ONNX Runtime's intra-op threads (``None``: its default, one per core).
        batch_size: samples per call of the session.

    Attributes:
        meta: the checkpoint metadata; precision, decoder: as exported.
    """

    def __init__(self, path: str | os.PathLike[str], name: str = "POVL-ONNX", threads: int | None = None,
                 batch_size: int = 8192) -> None:
        self.path = Path(path)
        self.name = name
        self.batch_size = batch_size
        props = {p.key: p.value for p in _read_proto(self.path).metadata_props}
        self.meta = _parse_metadata(props, self.path)
        self.precision, self.decoder = props.get(PRECISION_KEY, "fp32"), props.get(DECODER_KEY, "one_pass")
        model = self.meta["model"]
        self.horizon = int(model.get("horizon", 25))
        self.input_shape = (int(model.get("max_observation", 15)), int(model.get("n_features", 38)))
        try:
            self.session = _session(str(self.path), threads)
        except _ORT_ERRORS as exc:
            raise PovlInputError(f"{self.path}: ONNX Runtime cannot load it ({str(exc).splitlines()[0]})") from None
        names = ([i.name for i in self.session.get_inputs()], [o.name for o in self.session.get_outputs()])
        self.modes = int(model.get("modes", 1))
        if names != (list(INPUTS), output_names(self.modes)):
            raise PovlInputError(f"{self.path}: inputs/outputs {names}, a {self.modes}-mode POVL model has "
                                 f"{list(INPUTS)} -> {output_names(self.modes)}")

    def params(self, observation: np.ndarray, padding_mask: np.ndarray) -> np.ndarray:
        """``(B, H, 5)`` float32 Gaussian parameters of ``observation`` ``(B, T, 38)``, ``padding_mask`` ``(B, T)``."""
        return self.outputs(observation, padding_mask, [OUTPUT])[0]

    def outputs(self, observation: np.ndarray, padding_mask: np.ndarray, names: list[str]) -> list[np.ndarray]:
        """The graph's outputs ``names`` (of :func:`output_names`) for ``observation`` ``(B, T, 38)`` and
        ``padding_mask`` ``(B, T)``, float32."""
        if observation.shape[1:] != self.input_shape or padding_mask.shape != observation.shape[:2]:
            raise PovlInputError(f"{self.path}: observations (B, {self.input_shape[0]}, {self.input_shape[1]}) and "
                                 f"masks (B, {self.input_shape[0]}) expected, got {observation.shape} and "
                                 f"{padding_mask.shape}")
        chunks = [self.session.run(names, {
            INPUTS[0]: np.ascontiguousarray(observation[i : i + self.batch_size], dtype=np.float32),
            INPUTS[1]: np.ascontiguousarray(padding_mask[i : i + self.batch_size], dtype=np.bool_),
        }) for i in range(0, len(observation), self.batch_size)]
        if not chunks:
            empty = {OUTPUT: (0, self.horizon, 5), MODE_OUTPUTS[0]: (0, self.modes, self.horizon, 5),
                     MODE_OUTPUTS[1]: (0, self.modes)}
            return [np.zeros(empty[name], np.float32) for name in names]
        return [np.concatenate([chunk[j] for chunk in chunks]) for j in range(len(names))]

    def predict(self, batch: Batch) -> Prediction:
        """The forecast; a K-mode model's prediction also carries its modes (as :class:`NeuralPredictor`)."""
        names = output_names(self.modes)
        got = [x.astype(np.float64) for x in self.outputs(batch.observation, batch.padding_mask, names)]
        params = got[0]
        prediction = Prediction(params[..., :2], covariance(params[..., 2:4], params[..., 4]))
        if self.modes == 1:
            return prediction
        modes, log_prob = got[1], got[2]
        return replace(prediction, mode_mean=modes[..., :2], mode_cov=covariance(modes[..., 2:4], modes[..., 4]),
                       mode_probability=np.exp(log_prob))
