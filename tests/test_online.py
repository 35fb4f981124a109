"""The online scene on real SUMO recordings: its features equal ``povl prepare``'s, and ``povl predict``
writes forecasts whose errors equal ``povl evaluate``'s on the same samples."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from povl.data import Recording, read_recording
from povl.errors import PovlInputError
from povl.eval import evaluate
from povl.features import FeatureConfig, build_scenes, compute_features, open_prepared, prepare
from povl.models import NeuralPredictor, load_checkpoint
from povl.online import Frame, OnlineScene, recording_frames
from povl.online.forecast import StreamingPredictor
from povl.road import PATH_MAIN
from tests.conftest import REPO, run_povl

MAKE_HIGHD = REPO.parent / "shared" / "tools" / "make_highd.py"
needs_highd = pytest.mark.skipif(not MAKE_HIGHD.exists(), reason="shared/tools/make_highd.py is not beside the repo")


@pytest.fixture(scope="module")
def highd_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A one-minute highD-format recording of both driving directions, simulated with SUMO."""
    out = tmp_path_factory.mktemp("highd")
    subprocess.run([sys.executable, str(MAKE_HIGHD), "--out", str(out), "--minutes", "1", "--veh-per-hour", "2200",
                    "--seed", "5"], check=True, capture_output=True)
    return out


def _offline(recording: Recording, config: FeatureConfig) -> pd.DataFrame:
    """``prepare``'s rows: road key, track, step, path, observation length so far and the features."""
    parts = []
    for scene in build_scenes(recording, config):
        starts = np.flatnonzero(np.r_[True, scene.segment[1:] != scene.segment[:-1]])
        first = np.repeat(starts, np.diff(np.r_[starts, len(scene)]))
        parts.append(pd.DataFrame({"key": scene.direction, "track_id": scene.track_id, "step": scene.step,
                                   "path": scene.path.astype(int), "observed": np.arange(len(scene)) - first + 1,
                                   "features": list(compute_features(scene, config))}))
    return pd.concat(parts).sort_values(["key", "track_id", "step"]).reset_index(drop=True)


def _online(recording: Recording, config: FeatureConfig) -> pd.DataFrame:
    """The same rows from the online scene, one frame at a time at the recording's rate."""
    scene = OnlineScene.for_recording(recording, config)
    parts = []
    for frame in recording_frames(recording):
        obs = scene.update(frame)
        if obs is None:
            continue
        parts.append(pd.DataFrame({"key": obs.road_key, "track_id": obs.track_id, "step": obs.step,
                                   "observed": obs.observed, "features": list(obs.features)}))
    return pd.concat(parts).sort_values(["key", "track_id", "step"]).reset_index(drop=True)


def _assert_same(recording: Recording) -> pd.DataFrame:
    config = FeatureConfig()
    offline, online = _offline(recording, config), _online(recording, config)
    assert len(offline) == len(online) > 1000
    for column in ("key", "track_id", "step", "observed"):
        np.testing.assert_array_equal(offline[column].to_numpy(), online[column].to_numpy(), err_msg=column)
    np.testing.assert_allclose(np.stack(online["features"]), np.stack(offline["features"]), atol=1e-5, rtol=0)
    return offline


def _with_gaps_and_reused_ids(recording: Recording) -> Recording:
    """Every 7th track loses two sample steps mid-way; a later track takes the id of one that has left."""
    tracks = recording.tracks
    ids = recording.track_meta["track_id"].to_numpy()
    middle = tracks.groupby("track_id")["frame"].transform(lambda f: f.iloc[len(f) // 2]).to_numpy()
    gap = np.isin(tracks["track_id"].to_numpy(), ids[::7]) & (np.abs(tracks["frame"].to_numpy() - middle) <= 6)
    tracks = tracks[~gap].copy()
    meta = recording.track_meta.set_index("track_id")
    first_gone = int(meta["final_frame"].idxmin())
    later = meta[(meta["initial_frame"] > meta.loc[first_gone, "final_frame"] + 10)
                 & (meta["vehicle_class"] == meta.loc[first_gone, "vehicle_class"])].index[0]
    tracks.loc[tracks["track_id"] == later, "track_id"] = first_gone
    tracks = tracks.sort_values(["track_id", "frame"], kind="stable").reset_index(drop=True)
    return dataclasses.replace(recording, tracks=tracks, track_meta=recording.track_meta[recording.track_meta[
        "track_id"] != later])


def test_online_features_equal_prepare_on_interchanges(ramp_dataset: Path) -> None:
    for number in (1, 2):  # the weaving section, the exit
        offline = _assert_same(read_recording(ramp_dataset / "data" / f"{number:02d}_tracks.csv"))
        assert (offline["path"] != PATH_MAIN).mean() > 0.02, "slip-road and off-ramp vehicles are covered"


def test_online_features_equal_prepare_with_gaps_and_reused_ids(ramp_dataset: Path) -> None:
    recording = _with_gaps_and_reused_ids(read_recording(ramp_dataset / "data" / "01_tracks.csv"))
    offline = _assert_same(recording)
    restarts = offline["observed"] == 1
    assert restarts.sum() > recording.track_meta.shape[0], "gaps and a reused id restart observations"


def test_five_hertz_ticks_give_the_same_features_as_the_recordings_rate(ramp_dataset: Path) -> None:
    recording = read_recording(ramp_dataset / "data" / "02_tracks.csv")
    config = FeatureConfig()
    full_rate = OnlineScene.for_recording(recording, config)
    ticks = OnlineScene(full_rate.roads, config, config.sample_rate_hz)
    compared = 0
    for frame in recording_frames(recording, full_rate.frame_step):
        expected = full_rate.update(frame)
        got = ticks.update(dataclasses.replace(frame, frame=frame.frame // full_rate.frame_step))
        assert got is not None and expected is not None and got.step == expected.step
        np.testing.assert_array_equal(got.track_id, expected.track_id)
        np.testing.assert_array_equal(got.batch.observation, expected.batch.observation)
        compared += len(got.track_id)
    assert compared > 1000


@needs_highd
def test_online_features_equal_prepare_on_highd(highd_dataset: Path) -> None:
    offline = _assert_same(read_recording(highd_dataset / "01_tracks.csv"))
    assert set(offline["key"]) == {1, 2}, "both driving directions"


def test_a_vehicle_gets_forecasts_from_its_second_step(ramp_dataset: Path, small_checkpoint: Path) -> None:
    recording = read_recording(ramp_dataset / "data" / "01_tracks.csv")
    model, meta = load_checkpoint(small_checkpoint)
    stream = StreamingPredictor(OnlineScene.for_recording(recording, FeatureConfig.from_json(meta["features"])),
                                NeuralPredictor(model))
    seen: dict[int, int] = {}
    checked = 0
    for frame in recording_frames(recording):
        result = stream.update(frame)
        if result is None:
            continue
        current = set(frame.track_id.tolist())
        predicted = set(result.track_id.tolist())
        assert predicted <= current
        for track in current:
            seen[track] = seen.get(track, 0) + 1
        new = {t for t in current if seen[t] == 1}
        second = {t for t in current if seen[t] == 2}
        assert not new & predicted, "a vehicle seen once has no forecast"
        assert second <= predicted, "from its second step on it has one"
        checked += len(second)
        assert np.isfinite(result.xy).all() and result.xy.shape[1:] == (25, 2)
        assert (np.linalg.eigvalsh(result.cov) > 0).all()
        seen = {t: n for t, n in seen.items() if t in current}
    assert checked > 50


def _recorded_centres(tracks_csv: Path, highd: bool) -> pd.DataFrame:
    raw = pd.read_csv(tracks_csv)
    if highd:
        return pd.DataFrame({"track_id": raw["id"], "frame": raw["frame"], "x_true": raw["x"] + raw["width"] / 2,
                             "y_true": raw["y"] + raw["height"] / 2})
    return pd.DataFrame({"track_id": raw["trackId"], "frame": raw["frame"], "x_true": raw["xCenter"],
                         "y_true": raw["yCenter"]})


def _rmse_of_file(forecasts: Path, prepared: Path, tracks_csv: Path, highd: bool) -> tuple[np.ndarray, int]:
    """RMSE [m] at 1..5 s of the file's forecasts made at evaluate's 15-step samples, and their count."""
    _, recordings = open_prepared(prepared)
    (test,) = [r for r in recordings if r.split == "test"]
    a = test.arrays
    rows = np.asarray(a["sample_row"])[np.asarray(a["sample_len"]) == 15]
    samples = pd.DataFrame({"track_id": np.asarray(a["track_id"])[rows], "frame": np.asarray(a["step"])[rows] * 5})
    table = pd.read_parquet(forecasts)
    table = table[table["observed_steps"] == 15].merge(samples, on=["track_id", "frame"])
    table["future_frame"] = table["frame"] + 5 * table["step"].astype(int)
    truth = _recorded_centres(tracks_csv, highd).rename(columns={"frame": "future_frame"})
    table = table.merge(truth, on=["track_id", "future_frame"])
    se = (table["x"] - table["x_true"]) ** 2 + (table["y"] - table["y_true"]) ** 2
    rmse = [float(np.sqrt(se[table["step"] == k].mean())) for k in (5, 10, 15, 20, 25)]
    return np.array(rmse), int((table["step"] == 25).sum())


def _evaluate_rmse(prepared: Path, checkpoint: Path, out: Path, fit_on: Path) -> tuple[np.ndarray, int]:
    results = evaluate(prepared, out, {"POVL": checkpoint}, max_samples=10**7, progress=False, fit_dir=fit_on)
    fifteen = results["models"]["POVL"]["by_observation_length"]["15"]
    return np.array(fifteen["at_step"]), fifteen["samples"]


def test_predict_file_has_evaluates_errors_on_exid(short_dataset: Path, short_prepared: Path, small_checkpoint: Path,
                                                 tmp_path: Path) -> None:
    tracks = short_dataset / "data" / "03_tracks.csv"
    out = tmp_path / "forecasts.parquet"
    result = run_povl("predict", str(tracks), "--model", str(small_checkpoint), "--out", str(out), "--json")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["forecasts"] > 1000
    from_file, count = _rmse_of_file(out, short_prepared, tracks, highd=False)
    expected, samples = _evaluate_rmse(short_prepared, small_checkpoint, tmp_path / "eval", short_prepared)
    assert count == samples > 500
    np.testing.assert_allclose(from_file, expected, rtol=1e-4)


@needs_highd
def test_predict_file_is_in_highds_frame_with_evaluates_errors(highd_dataset: Path, short_prepared: Path,
                                                              small_checkpoint: Path, tmp_path: Path) -> None:
    splits = tmp_path / "splits.yaml"
    splits.write_text("test: [1]\n")
    prepare(highd_dataset, tmp_path / "prepared", splits_file=splits, workers=1, progress=False)
    tracks = highd_dataset / "01_tracks.csv"
    out = tmp_path / "forecasts.parquet"
    result = run_povl("predict", str(tracks), "--model", str(small_checkpoint), "--out", str(out))
    assert result.returncode == 0, result.stderr
    from_file, count = _rmse_of_file(out, tmp_path / "prepared", tracks, highd=True)
    expected, samples = _evaluate_rmse(tmp_path / "prepared", small_checkpoint, tmp_path / "eval", short_prepared)
    assert count == samples > 500
    np.testing.assert_allclose(from_file, expected, rtol=1e-4)
    assert from_file[0] < 1.0, "one second ahead the forecast is near the recorded box centre in highD's frame"


def test_bad_frames_are_clear_errors(ramp_dataset: Path) -> None:
    recording = read_recording(ramp_dataset / "data" / "01_tracks.csv")
    scene = OnlineScene.for_recording(recording, FeatureConfig())
    frames = recording_frames(recording)
    first = next(frames)
    scene.update(first)
    with pytest.raises(PovlInputError, match="does not come after"):
        scene.update(first)
    values = {f.name: getattr(first, f.name) for f in dataclasses.fields(first)}
    with pytest.raises(PovlInputError, match="not finite"):
        Frame(**{**values, "vx": np.full(len(first), np.nan)})
    with pytest.raises(PovlInputError, match="appears twice"):
        Frame(**{**values, "track_id": np.zeros(len(first), np.int64)})


def test_predict_refuses_bad_input_in_one_line(tmp_path: Path, small_checkpoint: Path, ramp_dataset: Path) -> None:
    broken = tmp_path / "data"
    broken.mkdir()
    (broken / "01_tracks.csv").write_text("not,a\nrecording,file\n")
    out = tmp_path / "f.parquet"
    tracks = ramp_dataset / "data" / "01_tracks.csv"
    for args in (("predict", str(broken / "01_tracks.csv"), "--model", str(small_checkpoint), "--out", str(out)),
                 ("predict", str(tracks), "--model", str(tmp_path / "missing"), "--out", str(out))):
        result = run_povl(*args)
        assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert "Traceback" not in result.stderr
    assert not out.exists(), "no half-written output"


def test_predict_with_the_exported_onnx_model_equals_pytorch(ramp_dataset: Path, small_checkpoint: Path,
                                                             tmp_path: Path) -> None:
    onnx_file = tmp_path / "small.onnx"
    result = run_povl("export", str(small_checkpoint), "--out", str(onnx_file))
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["fp32_max_deviation_m"] < 0.01
    tracks = ramp_dataset / "data" / "02_tracks.csv"
    for model, out in ((small_checkpoint, tmp_path / "torch.parquet"), (onnx_file, tmp_path / "onnx.parquet")):
        result = run_povl("predict", str(tracks), "--model", str(model), "--out", str(out))
        assert result.returncode == 0, result.stderr
    torch_table, onnx_table = pd.read_parquet(tmp_path / "torch.parquet"), pd.read_parquet(tmp_path / "onnx.parquet")
    assert len(torch_table) == len(onnx_table) > 10_000
    np.testing.assert_array_equal(torch_table["track_id"], onnx_table["track_id"])
    gap = np.hypot(torch_table["x"] - onnx_table["x"], torch_table["y"] - onnx_table["y"])
    assert gap.max() < 0.01, "fp32 ONNX Runtime forecasts are within 1 cm of PyTorch's"
