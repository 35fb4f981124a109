"""``povl prepare``: recordings -> per-row arrays and sample indices on disk, cached by content hash.

Layout of a prepared folder::

    manifest.json                 config and its hash, per recording: split, source file hashes,
                                  the tracking noise added to it (``--train-noise``: train and val),
                                  counts and folder; normalisation statistics of the training split;
                                  the feature version
    rec_NN_<key>/features.npy     (N, 38) float32 (feature version 2: the paper's 28 + 10 flags)
                 frenet.npy       (N, 4) float64: s_main, d_main, s_ramp, d_ramp [m]
                 xy.npy           (N, 2) float64: centre x, y [m]
                 path.npy, segment.npy, track_id.npy, step.npy
                 direction.npy    (N,) int8: road key (exiD carriageway index, highD driving direction)
                 ramp.npy         (N,) int8: ramp of the row within its carriageway (-1: none); the
                                  manifest names them
                 sample_row.npy   (S,) int64, sample_len.npy (S,) int8
                 kinematics.npy   (N, 7) float64: the source's x, y [m], heading [rad], vx, vy [m/s],
                                  ax, ay [m/s^2] at the row (before any --train-noise)
                 lanelet.npy      (N,) int64 (-1: unknown); size.npy (N, 2) float64: length, width [m]
                 road.json        the recording's road (data.road_description), to rebuild it
                                  without reading the recording

``key`` hashes the feature configuration with the source files' SHA-256, so a second run with the
same inputs only re-hashes them, and a changed input or configuration rebuilds exactly what changed.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from tqdm import tqdm

from povl import __version__
from povl.atomic import config_hash, file_sha256, temporary_directory_beside, write_json_atomic
from povl.data import Recording, read_recording
from povl.data.exid import sibling
from povl.data.road_description import road_description
from povl.data.tracking_noise import TrackingNoise, check_noise_range, perturb_tracks, train_noise
from povl.data.vehicle_states import KINEMATICS
from povl.errors import PovlInputError
from povl.executor import Executor, ordered_map
from povl.features.config import (
    EXISTS_COLUMNS,
    FEATURE_NAMES,
    FEATURE_VERSION,
    N_FEATURES,
    SURROUNDING_COLUMNS,
    FeatureConfig,
)
from povl.features.features import compute_features
from povl.features.samples import sample_index
from povl.features.scene import build_scenes

MANIFEST = "manifest.json"
PIPELINE_VERSION = 1  # bump when the arrays change for the same inputs and configuration
SPLITS = ("train", "val", "test")
NOISED_SPLITS = ("train", "val")  # the splits ``--train-noise`` perturbs; test recordings are read as they are
RECORD_COUNTS = ("rows", "tracks", "samples", "feature_sum", "feature_sumsq", "real_count", "real_sum", "real_sumsq",
                 "off_road_rows", "roads")
ARRAYS = ("features", "frenet", "xy", "path", "segment", "track_id", "step", "direction", "ramp", "sample_row",
          "sample_len")
# what the closed loop replays besides the features: the recorded kinematics (as the source files have
# them, before any --train-noise), lanelets and sizes of every row; folders prepared before they
# existed lack them (the closed loop then reads the source recording) and are completed by povl prepare
REPLAY_ARRAYS = ("kinematics", "lanelet", "size")
ROAD_FILE = "road.json"


def find_recordings(dataset_dir: Path) -> list[Path]:
    """``NN_tracks.csv`` files of a dataset folder (``data/`` inside it, or the folder itself)."""
    folder = dataset_dir / "data" if (dataset_dir / "data").is_dir() else dataset_dir
    found = sorted(folder.glob("*_tracks.csv"))
    if not found:
        raise PovlInputError(f"{dataset_dir}: no NN_tracks.csv recordings found")
    return found


def _recording_id(tracks: Path) -> int:
    prefix = tracks.name.removesuffix("_tracks.csv")
    if not prefix.isdigit():
        raise PovlInputError(f"{tracks}: expected a file named NN_tracks.csv")
    return int(prefix)


def assign_splits(dataset_dir: Path, ids: Sequence[int], splits_file: Path | None) -> dict[int, str]:
    """Split by recording: a YAML file ``{train: [ids], val: [...], test: [...]}``, else the splits
    of a generated benchmark (``benchmark.json``), else every 7th recording tests and the one
    before it validates."""
    if splits_file is not None:
        try:
            spec = yaml.safe_load(splits_file.read_text(encoding="utf-8"))
            mapping = {int(i): name for name in SPLITS for i in (spec.get(name) or [])}
        except (OSError, yaml.YAMLError, AttributeError, TypeError, ValueError) as exc:
            raise PovlInputError(f"{splits_file}: not a splits file ({str(exc).splitlines()[0]})") from None
    elif (dataset_dir / "benchmark.json").is_file():
        bench = json.loads((dataset_dir / "benchmark.json").read_text(encoding="utf-8"))
        mapping = {int(r["recording_id"]): r["split"] for r in bench["recordings"]}
    else:
        ordered = sorted(ids)
        mapping = {rid: ("test" if i % 7 == 6 else "val" if i % 7 == 5 else "train") for i, rid in enumerate(ordered)}
    missing = [i for i in ids if i not in mapping]
    if missing:
        raise PovlInputError(f"recordings {missing} have no split")
    return {i: mapping[i] for i in ids}


def check_source(record: dict[str, Any]) -> Path:
    """The tracks file of a prepared-manifest entry, checked to be read from the same files the
    folder was prepared from (:func:`source_files`: the CSVs and, for exiD, the map and site file).
    A regenerated or edited recording would otherwise be paired with the old recording's samples.

    Raises:
        PovlInputError: a source file changed since ``povl prepare``.
    """
    tracks = Path(record["tracks_file"])
    prepared_from = set(record.get("files_sha256", {}).values())
    if prepared_from and tracks.is_file() and {file_sha256(f) for f in source_files(tracks)} != prepared_from:
        raise PovlInputError(f"{tracks}: its recording changed since it was prepared (run povl prepare again; "
                             "it rebuilds what changed)")
    return tracks


def read_source(record: dict[str, Any]) -> Recording:
    """The source recording of a prepared-manifest entry (:func:`check_source`, then read)."""
    return read_recording(check_source(record))


def source_files(tracks: Path) -> list[Path]:
    """The files a recording is read from: its CSVs and, for exiD, its location's map and site file."""
    files = [tracks, sibling(tracks, "tracksMeta.csv"), sibling(tracks, "recordingMeta.csv")]
    maps = tracks.resolve().parent.parent / "maps"
    if maps.is_dir():
        pattern = "*"
        try:
            with open(files[2], encoding="utf-8") as handle:
                header, first = handle.readline().strip().split(","), handle.readline().strip().split(",")
            pattern = f"{int(first[header.index('locationId')])}_*"
        except (OSError, ValueError, IndexError):
            pass  # the reader reports a broken meta file; hash every map meanwhile
        files += sorted(p for p in maps.rglob(pattern) if p.suffix in {".osm", ".yaml"})
    return [f for f in files if f.is_file()]


def _source_name(path: Path, dataset: Path) -> str:
    """A source file's name relative to the dataset folder, so keys do not depend on where it lives."""
    resolved, root = path.resolve(), dataset.resolve()
    return str(resolved.relative_to(root)) if resolved.is_relative_to(root) else resolved.name


def _prepare_one(args: tuple[Path, FeatureConfig, Path, TrackingNoise | None]) -> dict[str, Any]:
    tracks, config, target, noise = args
    recording = source = read_recording(tracks)
    if noise is not None:
        recording = replace(recording, tracks=perturb_tracks(recording.tracks, noise, recording.frame_rate))
    report: dict[str, int] = {}
    scenes = build_scenes(recording, config, report)
    parts: dict[str, list[np.ndarray]] = {name: [] for name in ARRAYS}
    row_offset = segment_offset = 0
    for scene in scenes:
        rows, lengths = sample_index(scene.segment, config)
        parts["features"].append(compute_features(scene, config))
        parts["frenet"].append(np.stack([scene.s_main, scene.d_main, scene.s_slip, scene.d_slip], axis=1))
        parts["xy"].append(np.stack([scene.x, scene.y], axis=1))
        parts["path"].append(scene.path.astype(np.int8))
        parts["segment"].append((scene.segment + segment_offset).astype(np.int32))
        parts["track_id"].append(scene.track_id.astype(np.int64))
        parts["step"].append(scene.step.astype(np.int64))
        parts["direction"].append(np.full(len(scene), scene.direction, np.int8))
        parts["ramp"].append(scene.ramp.astype(np.int8))
        parts["sample_row"].append(rows + row_offset)
        parts["sample_len"].append(lengths)
        row_offset += len(scene)
        segment_offset += int(scene.segment[-1]) + 1
    arrays = {name: np.concatenate(chunks) for name, chunks in parts.items()}
    arrays |= replay_arrays(source, arrays["track_id"], arrays["step"], config)
    tmp = temporary_directory_beside(target)
    try:
        for name, values in arrays.items():
            np.save(tmp / f"{name}.npy", values)
        (tmp / ROAD_FILE).write_text(json.dumps(road_description(source.road)), encoding="utf-8")
        if target.exists():
            shutil.rmtree(target)
        os.replace(tmp, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    feats = arrays["features"].astype(np.float64)
    real = _real_vehicle_mask(feats)
    real_feats = np.where(real, feats, 0.0)
    return {
        "rows": len(feats),
        "tracks": len(np.unique(arrays["track_id"])),
        "samples": len(arrays["sample_row"]),
        "feature_sum": feats.sum(axis=0).tolist(),
        "feature_sumsq": (feats * feats).sum(axis=0).tolist(),
        "real_count": real.sum(axis=0).tolist(),
        "real_sum": real_feats.sum(axis=0).tolist(),
        "real_sumsq": (real_feats * real_feats).sum(axis=0).tolist(),
        "off_road_rows": report.get("off_road_rows", 0),
        "roads": {str(scene.direction): {"name": scene.road.name, "ramps": [r.name for r in scene.road.ramps]}
                  for scene in scenes},
    }


def replay_arrays(recording: Recording, track_id: np.ndarray, step: np.ndarray, config: FeatureConfig
                  ) -> dict[str, np.ndarray]:
    """The :data:`REPLAY_ARRAYS` of rows ``(track_id, step)`` ``(N,)`` of ``recording``."""
    frame = np.asarray(step, np.int64) * config.frame_step(recording.frame_rate)
    kinematics, lanelet = recorded_kinematics(recording, np.asarray(track_id, np.int64), frame)
    meta = recording.track_meta.set_index("track_id")
    size = np.stack([meta["length"].reindex(track_id).to_numpy(np.float64),
                     meta["width"].reindex(track_id).to_numpy(np.float64)], axis=1).reshape(-1, 2)
    return {"kinematics": kinematics, "lanelet": lanelet, "size": size}


def recorded_kinematics(recording: Recording, track_id: np.ndarray, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The recording's :data:`~povl.data.vehicle_states.KINEMATICS` columns ``(N, 7)`` and lanelet ``(N,)``
    at each ``(track_id, frame)``."""
    tracks = recording.tracks
    key = tracks["track_id"].to_numpy() * (1 << 32) + tracks["frame"].to_numpy()
    order = np.argsort(key, kind="stable")
    wanted = np.asarray(track_id, np.int64) * (1 << 32) + np.asarray(frame, np.int64)
    pos = order[np.minimum(np.searchsorted(key[order], wanted), len(order) - 1)] if len(order) else wanted * 0
    return tracks[list(KINEMATICS)].to_numpy(np.float64)[pos], tracks["lanelet_id"].to_numpy(np.int64)[pos]


def _real_vehicle_mask(features: np.ndarray) -> np.ndarray:
    """``(N, F)`` bool: the entries that describe something real (a ghost's ds, dd do not)."""
    mask = np.ones(features.shape, dtype=bool)
    for ds_column, flag_column in zip(SURROUNDING_COLUMNS, EXISTS_COLUMNS, strict=True):
        exists = features[:, flag_column] > 0.5
        mask[:, ds_column] = mask[:, ds_column + 1] = exists
    return mask


def _mean_std(total: np.ndarray, total_sq: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    count = np.maximum(count, 1)
    mean = total / count
    std = np.sqrt(np.maximum(total_sq / count - mean**2, 0.0))
    return mean, np.where(std < 1e-6, 1.0, std)


def _normalisation(records: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Feature statistics of the training split.

    ``mean``/``std`` use real vehicles only for the surrounding vehicles' ``(ds, dd)`` (ghosts at
    +-400 m would otherwise dominate them); ``mean_with_ghosts``/``std_with_ghosts`` are over all
    rows, as the paper's normalisation (the no-flags ablation uses them). ``None`` without a train
    split (such a folder can be tested on, not trained on).
    """
    train = [r for r in records if r["split"] == "train"]
    if not train:
        return None
    count = sum(r["rows"] for r in train)
    mean, std = _mean_std(np.sum([r["real_sum"] for r in train], axis=0),
                          np.sum([r["real_sumsq"] for r in train], axis=0),
                          np.sum([r["real_count"] for r in train], axis=0))
    mean_all, std_all = _mean_std(np.sum([r["feature_sum"] for r in train], axis=0),
                                  np.sum([r["feature_sumsq"] for r in train], axis=0), np.full(N_FEATURES, count))
    return {"from": "train", "rows": int(count), "features": list(FEATURE_NAMES),
            "mean": mean.tolist(), "std": std.tolist(),
            "mean_with_ghosts": mean_all.tolist(), "std_with_ghosts": std_all.tolist()}


def prepare(
    dataset_dir: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    config: FeatureConfig | None = None,
    splits_file: Path | None = None,
    workers: int | None = None,
    progress: bool = True,
    train_noise_m: tuple[float, float] | None = None,
    noise_test: bool = False,
    executor: Executor | None = None,
) -> tuple[dict[str, Any], bool]:
    """Prepare (or reuse) the samples of every recording of ``dataset_dir`` (one folder or several,
    whose recording ids differ); return the manifest and whether nothing had to be rebuilt.
    The recordings are prepared on ``workers`` processes, or on ``executor`` (:mod:`povl.executor`:
    the local pool or Ray; the same arrays either way).

    Splits come from ``splits_file`` for every folder, else from each folder's own benchmark
    splits (see :func:`assign_splits`). ``train_noise_m`` ``(min, max)`` [m]: every recording of
    :data:`NOISED_SPLITS` (what training learns, selects and calibrates on) gets a tracking-like position
    error (:func:`povl.data.tracking_noise.train_noise`, its sigma drawn from the range per
    recording) before its features are computed, added to whatever error it already carries; test
    recordings are read as they are, unless ``noise_test``: then they get their own draw too, to
    evaluate a model on tracker-like tracks (never for training: it changes what the test split is).

    Raises:
        PovlInputError: ``noise_test`` without ``train_noise_m``, a reversed range; unreadable or
            inconsistent inputs."""
    if noise_test and train_noise_m is None:
        raise PovlInputError("--noise-test needs --train-noise MIN MAX (the range of the test recordings' noise)")
    if train_noise_m is not None:
        check_noise_range(train_noise_m)
    noised_splits = (*NOISED_SPLITS, "test") if noise_test else NOISED_SPLITS
    datasets = [Path(dataset_dir)] if isinstance(dataset_dir, str | os.PathLike) else [Path(d) for d in dataset_dir]
    out = Path(out_dir)
    config = config or FeatureConfig()
    config_digest = config_hash({"pipeline": PIPELINE_VERSION, "feature_version": FEATURE_VERSION,
                                 "features": config.to_json()})
    found: list[tuple[Path, int, Path]] = []  # (tracks file, recording id, its dataset folder)
    splits: dict[int, str] = {}
    for dataset in datasets:
        tracks_files = find_recordings(dataset)
        ids = [_recording_id(t) for t in tracks_files]
        clash = sorted(set(ids) & set(splits))
        if clash:
            raise PovlInputError(f"{dataset}: recording ids {clash} also occur in another --data folder")
        splits.update(assign_splits(dataset, ids, splits_file))
        found += [(t, rid, dataset) for t, rid in zip(tracks_files, ids, strict=True)]

    previous = _load_manifest(out)
    records, jobs = [], []
    for tracks, rid, dataset in found:
        hashes = {_source_name(f, dataset): file_sha256(f) for f in source_files(tracks)}
        noise = train_noise(rid, train_noise_m) if train_noise_m is not None and splits[rid] in noised_splits else None
        keyed: dict[str, Any] = {"config": config_digest, "files": hashes}
        if noise is not None:  # a noise-free recording keeps the key it always had
            keyed["tracking_noise"] = noise.to_json()
        key = config_hash(keyed)
        folder = f"rec_{rid:02d}_{key}"
        record = {"recording_id": rid, "split": splits[rid], "key": key, "dir": folder,
                  "tracks_file": str(tracks), "files_sha256": hashes}
        if noise is not None:
            record["tracking_noise"] = noise.to_json()
        old = previous.get(key) if previous else None
        reusable = old is not None and all(k in old for k in RECORD_COUNTS)
        if reusable and all((out / folder / f"{a}.npy").is_file() for a in (*ARRAYS, *REPLAY_ARRAYS)) \
                and (out / folder / ROAD_FILE).is_file():
            record.update({k: old[k] for k in RECORD_COUNTS})
        else:
            jobs.append(((tracks, config, out / folder, noise), record))
        records.append(record)

    if jobs:
        bar = tqdm(total=len(jobs), desc="prepare", unit="rec", disable=not progress)
        results = []
        args = [job_args for job_args, _ in jobs]
        for result in ordered_map(_prepare_one, args, executor or Executor(workers=workers)):
            results.append(result)
            bar.update()
        bar.close()
        for (_, record), result in zip(jobs, results, strict=True):
            record.update(result)
    keep = {r["dir"] for r in records}
    for stale in out.glob("rec_*"):
        if stale.is_dir() and stale.name not in keep:
            shutil.rmtree(stale, ignore_errors=True)
    manifest = {
        "povl_version": __version__,
        "feature_version": FEATURE_VERSION,
        "config_hash": config_digest,
        "config": config.to_json(),
        "train_noise_m": None if train_noise_m is None else list(train_noise_m),
        "noised_splits": list(noised_splits) if train_noise_m is not None else [],
        "dataset": str(datasets[0]) if len(datasets) == 1 else [str(d) for d in datasets],
        "recordings": records,
        "normalisation": _normalisation(records),
        "totals": {split: {"recordings": sum(r["split"] == split for r in records),
                           "tracks": sum(r["tracks"] for r in records if r["split"] == split),
                           "samples": sum(r["samples"] for r in records if r["split"] == split)}
                   for split in SPLITS},
    }
    write_json_atomic(out / MANIFEST, manifest)
    return manifest, not jobs


def _load_manifest(out: Path) -> dict[str, dict[str, Any]] | None:
    path = out / MANIFEST
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
        return {r["key"]: r for r in manifest["recordings"]}
    except (OSError, json.JSONDecodeError, KeyError, TypeError):
        return None


@dataclass
class PreparedRecording:
    """Memory-mapped arrays of one prepared recording (names as in :data:`ARRAYS`, and
    :data:`REPLAY_ARRAYS` where the folder has them) and its road's description (``None``: none)."""

    recording_id: int
    split: str
    arrays: dict[str, np.ndarray]
    road: dict[str, Any] | None = None


def open_prepared(out_dir: str | os.PathLike[str]) -> tuple[dict[str, Any], list[PreparedRecording]]:
    """The manifest and the memory-mapped recordings of a prepared folder."""
    out = Path(out_dir)
    path = out / MANIFEST
    if not path.is_file():
        raise PovlInputError(f"{out}: not a prepared folder (no {MANIFEST}; run povl prepare)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise PovlInputError(f"{path}: unreadable manifest ({exc})") from None
    version = manifest.get("feature_version", 1)
    if version != FEATURE_VERSION:
        raise PovlInputError(f"{out}: prepared with feature version {version}, this povl uses {FEATURE_VERSION} "
                             f"(run povl prepare again; it rebuilds the folder)")
    recordings = []
    for record in manifest["recordings"]:
        folder = out / record["dir"]
        try:
            arrays = {name: np.load(folder / f"{name}.npy", mmap_mode="r", allow_pickle=False) for name in ARRAYS}
            road = None
            if all((folder / f"{name}.npy").is_file() for name in REPLAY_ARRAYS) and (folder / ROAD_FILE).is_file():
                arrays |= {name: np.load(folder / f"{name}.npy", mmap_mode="r", allow_pickle=False)
                           for name in REPLAY_ARRAYS}
                road = json.loads((folder / ROAD_FILE).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise PovlInputError(f"{folder}: unreadable prepared arrays ({exc})") from None
        if arrays["features"].shape[1:] != (N_FEATURES,):
            raise PovlInputError(f"{folder}: features are not (N, {N_FEATURES})")
        recordings.append(PreparedRecording(record["recording_id"], record["split"], arrays, road))
    return manifest, recordings
