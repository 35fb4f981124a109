"""Forecasts of every tracked vehicle from the online scene, and ``povl predict``'s forecast file.

The forecast file (Parquet) has one row per forecast and future step: ``track_id``, ``frame``
(the frame it is made at), ``observed_steps``, ``step`` (1..25), ``time_ahead_s``, the centre
``x, y`` [m] and its covariance ``cov_xx, cov_xy, cov_yy`` [m^2] in the recording's own frame
(exiD's local frame; highD's image frame with box centres); a K-mode model's file also has, per
forecast, each mode's rows (``mode``, ``probability``). A vehicle gets its first forecast at its
second sample step. The full schema is in ``docs/forecasts.md``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from povl.atomic import atomic_path
from povl.data import HighdRoad, Recording, read_recording
from povl.errors import PovlInputError
from povl.features.config import FeatureConfig
from povl.models import NeuralPredictor, Prediction, Predictor, load_checkpoint
from povl.online.frame import Frame, recording_frames
from povl.online.scene import Observations, OnlineScene

FORECAST_COLUMNS = ("track_id", "frame", "observed_steps", "step", "time_ahead_s", "x", "y", "cov_xx", "cov_xy",
                    "cov_yy")
MODE_COLUMNS = ("mode", "probability")  # a K-mode model's files only
COLUMN_TYPES = {"track_id": np.int64, "frame": np.int64, "observed_steps": np.int8, "step": np.int8,
                "time_ahead_s": np.float32, **dict.fromkeys(("x", "y", "cov_xx", "cov_xy", "cov_yy"), np.float64),
                "mode": np.int8, "probability": np.float32}
HIGHD_UPPER = 1
BATCH_VEHICLES = 4096  # forecasts predicted together by ``predict_recording``


@dataclass
class Forecasts:
    """Forecasts of the vehicles of one or more ticks, in the project's frame.

    Attributes:
        frame: ``(B,)`` frame each forecast is made at; track_id, road_key: ``(B,)``.
        observed_steps: ``(B,)`` observation length (2..T_max).
        prediction: Frenet displacements and covariances in each vehicle's path frame.
        xy: ``(B, H, 2)`` predicted centres [m]; cov: ``(B, H, 2, 2)`` their covariances [m^2].
        mode_xy, mode_cov: a K-mode model's modes ``(B, K, H, 2)`` [m] and ``(B, K, H, 2, 2)`` [m^2]
            (``None`` for a unimodal one); their probabilities are ``prediction.mode_probability``.
    """

    frame: NDArray[np.int64]
    track_id: NDArray[np.int64]
    road_key: NDArray[np.int64]
    observed_steps: NDArray[np.int64]
    prediction: Prediction
    xy: NDArray[np.float64]
    cov: NDArray[np.float64]
    mode_xy: NDArray[np.float64] | None = None
    mode_cov: NDArray[np.float64] | None = None


def forecast(observations: list[Observations], predictor: Predictor, scene: OnlineScene) -> Forecasts:
    """One predictor call for the ready vehicles of ``observations`` (ticks of ``scene``)."""
    from povl.features.samples import Batch

    batches = [o.batch for o in observations]
    batch = Batch.concatenate(batches)
    road_key = np.concatenate([o.road_key[o.ready] for o in observations])
    prediction = predictor.predict(batch)
    xy, cov = prediction.cartesian(batch, road_key, scene.roads.roads)
    mode_xy, mode_cov = (prediction.mode_cartesian(batch, road_key, scene.roads.roads) if prediction.modes > 1
                         else (None, None))
    return Forecasts(
        frame=np.concatenate([np.full(int(o.ready.sum()), o.frame, np.int64) for o in observations]),
        track_id=np.concatenate([o.track_id[o.ready] for o in observations]),
        road_key=road_key, observed_steps=batch.observation_length, prediction=prediction, xy=xy, cov=cov,
        mode_xy=mode_xy, mode_cov=mode_cov,
    )


class StreamingPredictor:
    """Frames in, forecasts of every vehicle observed for two or more steps out.

    Example::

        model, meta = load_checkpoint("checkpoints/small")
        stream = StreamingPredictor(OnlineScene(roads, FeatureConfig.from_json(meta["features"]), 25.0),
                                    NeuralPredictor(model))
        for frame in frames:                  # povl.online.Frame, one per tick
            forecasts = stream.update(frame)  # None between sample steps
    """

    def __init__(self, scene: OnlineScene, predictor: Predictor) -> None:
        self.scene = scene
        self.predictor = predictor

    def update(self, frame: Frame) -> Forecasts | None:
        """The forecasts at ``frame``; ``None`` for a frame between sample steps."""
        observations = self.scene.update(frame)
        return None if observations is None else forecast([observations], self.predictor, self.scene)


def load_predictor(model: str | os.PathLike[str]) -> tuple[Predictor, dict[str, Any]]:
    """A checkpoint folder (PyTorch) or an exported ``.onnx`` file (ONNX Runtime), with its metadata."""
    path = Path(model)
    if path.suffix == ".onnx":
        from povl.models.export import OnnxPredictor, onnx_metadata

        return OnnxPredictor(path), onnx_metadata(path)
    network, meta = load_checkpoint(path)
    return NeuralPredictor(network, name="POVL"), meta


def source_frame(road: Any, road_key: NDArray[np.int64], xy: NDArray[np.float64], cov: NDArray[np.float64]
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Centres ``(B, H, 2)`` [m] and covariances ``(B, H, 2, 2)`` from the project's frame into the
    recording's own: exiD's is the same; highD's is undone (the upper carriageway turned back about
    ``x_span``, the lower one's y flipped back, y down)."""
    if not isinstance(road, HighdRoad):
        return xy, cov
    out = xy.copy()
    upper = (np.asarray(road_key) == HIGHD_UPPER)[:, None]
    out[..., 0] = np.where(upper, road.x_span - xy[..., 0], xy[..., 0])
    out[..., 1] = np.where(upper, xy[..., 1], -xy[..., 1])
    flipped = cov.copy()
    flipped[..., 0, 1] = flipped[..., 1, 0] = -cov[..., 0, 1]  # one axis reversed either way
    return out, flipped


def _chunks(scene: OnlineScene, frames: Iterator[Frame]) -> Iterator[list[Observations]]:
    """The scene's ticks, grouped so that each group holds about ``BATCH_VEHICLES`` ready vehicles."""
    group: list[Observations] = []
    count = 0
    for frame in frames:
        observations = scene.update(frame)
        if observations is None or not observations.ready.any():
            continue
        group.append(observations)
        count += int(observations.ready.sum())
        if count >= BATCH_VEHICLES:
            yield group
            group, count = [], 0
    if group:
        yield group


def forecast_table(recording: Recording, predictor: Predictor, config: FeatureConfig, progress: bool = False
                   ) -> dict[str, np.ndarray]:
    """Every forecast of a recording streamed through the online scene: the columns of the file (with a
    K-mode model also ``mode`` and ``probability``, :func:`forecast_rows`)."""
    scene = OnlineScene.for_recording(recording, config)
    parts: dict[str, list[np.ndarray]] = {}
    frames = recording_frames(recording, scene.frame_step)
    n_ticks = len(np.unique(recording.tracks["frame"].to_numpy() // scene.frame_step))
    with tqdm(total=n_ticks, desc="predict", unit="tick", disable=not progress) as bar:
        for group in _chunks(scene, frames):
            for name, column in forecast_rows(forecast(group, predictor, scene), recording.road, config).items():
                parts.setdefault(name, []).append(column)
            bar.update(len(group))
    if not parts:
        return {name: np.zeros(0, dtype) for name, dtype in COLUMN_TYPES.items() if name in FORECAST_COLUMNS}
    return {name: np.concatenate(chunks) for name, chunks in parts.items()}


def forecast_rows(result: Forecasts, road: Any, config: FeatureConfig) -> dict[str, np.ndarray]:
    """The file's rows of ``result``: per forecast its ``H`` steps; with K modes first the moment-matched
    forecast (``mode`` -1, ``probability`` 1), then each mode's ``H`` steps (``mode`` 0..K-1, its
    probability)."""
    horizon = config.horizon
    xy, cov = source_frame(road, result.road_key, result.xy, result.cov)
    probability = np.ones((len(result.track_id), 1))
    if result.mode_xy is not None and result.mode_cov is not None:
        k = result.mode_xy.shape[1]
        mode_xy, mode_cov = source_frame(road, np.repeat(result.road_key, k), result.mode_xy.reshape(-1, horizon, 2),
                                         result.mode_cov.reshape(-1, horizon, 2, 2))
        xy = np.concatenate([xy[:, None], mode_xy.reshape(-1, k, horizon, 2)], axis=1)  # (B, 1 + K, H, 2)
        cov = np.concatenate([cov[:, None], mode_cov.reshape(-1, k, horizon, 2, 2)], axis=1)
        probability = np.concatenate([probability, result.prediction.mode_probability], axis=1)
    else:
        xy, cov = xy[:, None], cov[:, None]
    b, m = xy.shape[:2]
    per_row = m * horizon  # rows of one forecast
    steps = np.tile(np.arange(1, horizon + 1), b * m)
    rows = {
        "track_id": np.repeat(result.track_id, per_row), "frame": np.repeat(result.frame, per_row),
        "observed_steps": np.repeat(result.observed_steps, per_row).astype(np.int8),
        "step": steps.astype(np.int8), "time_ahead_s": (steps / config.sample_rate_hz).astype(np.float32),
        "x": xy[..., 0].ravel(), "y": xy[..., 1].ravel(),
        "cov_xx": cov[..., 0, 0].ravel(), "cov_xy": cov[..., 0, 1].ravel(), "cov_yy": cov[..., 1, 1].ravel(),
    }
    if m > 1:
        rows["mode"] = np.tile(np.repeat(np.arange(-1, m - 1), horizon), b).astype(np.int8)
        rows["probability"] = np.repeat(probability, horizon, axis=1).ravel().astype(np.float32)
    return rows


def predict_recording(tracks: str | os.PathLike[str], model: str | os.PathLike[str], out: str | os.PathLike[str],
                      progress: bool = True) -> dict[str, Any]:
    """``povl predict``: stream a recording through the online scene and write every forecast.

    Returns a summary (forecasts, vehicles, ticks, rows written).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    predictor, meta = load_predictor(model)
    if "features" not in meta:
        raise PovlInputError(f"{model}: the checkpoint does not say which features it was trained on")
    config = FeatureConfig.from_json(meta["features"])
    recording = read_recording(tracks)
    columns = forecast_table(recording, predictor, config, progress)
    metadata = {"povl": json.dumps({
        "predictor": str(model), "recording_id": recording.recording_id, "format": recording.source_format,
        "frame_rate_hz": recording.frame_rate, "features": config.to_json(),
        "frame": "exiD local frame" if recording.source_format == "exid" else "highD image frame, box centres",
    })}
    table = pa.table(columns).replace_schema_metadata(metadata)
    with atomic_path(out) as tmp:
        pq.write_table(table, tmp)
    moment_matched = columns["mode"] == -1 if "mode" in columns else np.ones(len(columns["track_id"]), bool)
    return {"forecasts": int(moment_matched.sum()) // config.horizon, "rows": len(columns["track_id"]),
            "modes": int(columns["mode"].max()) + 1 if "mode" in columns else 1,
            "vehicles": len(np.unique(columns["track_id"])), "out": str(out)}
