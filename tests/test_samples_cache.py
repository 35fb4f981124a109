"""Sample index, batches, splits by recording, normalisation and the on-disk cache of ``povl prepare``."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from povl.errors import PovlInputError
from povl.features import FeatureConfig, make_batch, open_prepared, prepare, sample_index
from povl.features.cache import read_source
from tests.conftest import run_povl


def test_sample_index_counts_every_track_step_and_length() -> None:
    config = FeatureConfig()  # 2..15 observed steps, 25 predicted
    segment = np.array([0] * 30 + [1] * 10 + [2] * 45)
    rows, lengths = sample_index(segment, config)
    # segment 0: current positions 1..4 (4 + 25 <= 29), lengths 2..p+1 -> 1+2+3+4 samples
    first = rows < 30
    assert sorted(zip(rows[first].tolist(), lengths[first].tolist(), strict=True)) == [
        (p, n) for p in range(1, 5) for n in range(2, p + 2)
    ]
    assert not ((rows >= 30) & (rows < 40)).any(), "a 10-step track has no 25-step future"
    # segment 2 (rows 40..84): positions 1..19, capped at 15 observed steps
    third = rows >= 40
    expected = sum(min(15, p + 1) - 1 for p in range(1, 20))
    assert third.sum() == expected and lengths[third].max() == 15


def test_batch_pads_in_front_and_slices_the_future() -> None:
    config = FeatureConfig()
    n = 60
    features = np.arange(n * 38, dtype=np.float32).reshape(n, 38)
    frenet = np.zeros((n, 4))
    frenet[:, 0] = np.arange(n) * 2.0  # s_main grows 2 m a step
    frenet[:, 1] = 1.0
    frenet[:, 2] = np.arange(n) * 2.0 + 100.0  # s_slip
    frenet[:, 3] = -0.5 * np.arange(n)
    path = np.zeros(n, np.int8)
    path[20] = 1
    batch = make_batch(features, frenet, path, np.array([10, 20]), np.array([3, 15]), config)
    assert batch.observation.shape == (2, 15, 38) and batch.future.shape == (2, 25, 2)
    np.testing.assert_array_equal(batch.padding_mask[0], [True] * 12 + [False] * 3)
    np.testing.assert_array_equal(batch.observation[0, -1], features[10])  # most recent step last
    np.testing.assert_array_equal(batch.observation[0, -3], features[8])
    assert not batch.observation[0, :12].any()
    np.testing.assert_array_equal(batch.observation[1, 0], features[6])
    np.testing.assert_allclose(batch.future[0, :, 0], 2.0 * np.arange(1, 26))
    np.testing.assert_allclose(batch.future[0, :, 1], 0.0)
    # a slip-road sample's future is in the slip frame
    np.testing.assert_allclose(batch.future[1, :, 1], -0.5 * np.arange(1, 26))
    np.testing.assert_allclose(batch.origin[1], [140.0, -10.0])


@pytest.fixture()
def split_file(tmp_path: Path) -> Path:
    path = tmp_path / "splits.yaml"
    path.write_text("train: [1]\nval: [2]\ntest: [3]\n")
    return path


def test_splits_are_by_recording_and_normalisation_uses_training_only(
    short_dataset: Path, tmp_path: Path, split_file: Path
) -> None:
    manifest, cached = prepare(short_dataset, tmp_path / "prep", splits_file=split_file, workers=2, progress=False)
    assert not cached
    _, recordings = open_prepared(tmp_path / "prep")
    by_split = {r.split: r for r in recordings}
    assert set(by_split) == {"train", "val", "test"}

    def sampled_tracks(rec) -> set[tuple[int, int]]:
        rows = np.asarray(rec.arrays["sample_row"])
        return {(rec.recording_id, int(t)) for t in np.unique(np.asarray(rec.arrays["track_id"])[rows])}

    train, test = sampled_tracks(by_split["train"]), sampled_tracks(by_split["test"])
    assert train and test and not train & test
    assert {rid for rid, _ in train} == {1} and {rid for rid, _ in test} == {3}
    feats = np.asarray(by_split["train"].arrays["features"], dtype=np.float64)
    for rec in recordings:  # every feature of every row is a finite number, ghosts included
        assert np.isfinite(np.asarray(rec.arrays["features"])).all()
        assert np.isin(np.asarray(rec.arrays["features"])[:, 26:28], [0, 1, 2, 3]).all()
    assert np.isin(feats[:, 28:], [0, 1]).all() and 0 < feats[:, 28:].mean() < 1  # flags: real and ghost slots
    norm = manifest["normalisation"]
    np.testing.assert_allclose(norm["mean_with_ghosts"], feats.mean(axis=0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(norm["std_with_ghosts"], np.where(feats.std(0) < 1e-6, 1, feats.std(0)),
                               rtol=1e-5, atol=1e-6)
    # the surrounding vehicles' statistics are over real vehicles only: no +-400 m ghost inside
    for slot in range(10):
        real = feats[:, 28 + slot] == 1
        ds = feats[real, 5 + 2 * slot]
        assert np.abs(ds).max() <= 150.0
        assert norm["mean"][5 + 2 * slot] == pytest.approx(ds.mean(), rel=1e-6, abs=1e-6)
        assert norm["std"][5 + 2 * slot] == pytest.approx(ds.std(), rel=1e-5)
        assert norm["std"][5 + 2 * slot] < norm["std_with_ghosts"][5 + 2 * slot]
    assert norm["mean"][:5] == pytest.approx(norm["mean_with_ghosts"][:5])
    assert manifest["feature_version"] == 2


def test_cache_is_reused_and_rebuilds_what_changed(short_dataset: Path, tmp_path: Path, split_file: Path) -> None:
    data = tmp_path / "data_copy"
    shutil.copytree(short_dataset, data)
    out = tmp_path / "prep"
    first, _ = prepare(data, out, splits_file=split_file, progress=False)
    again, cached = prepare(data, out, splits_file=split_file, progress=False)
    assert cached and again["recordings"] == first["recordings"]

    meta = data / "data" / "02_tracksMeta.csv"
    meta.write_text(meta.read_text().replace(",car", ",Car", 1))  # a changed input file
    changed, cached = prepare(data, out, splits_file=split_file, progress=False)
    assert not cached
    keys = {r["recording_id"]: r["key"] for r in first["recordings"]}
    new_keys = {r["recording_id"]: r["key"] for r in changed["recordings"]}
    assert new_keys[1] == keys[1] and new_keys[3] == keys[3] and new_keys[2] != keys[2]
    assert sorted(p.name for p in out.glob("rec_*")) == sorted(r["dir"] for r in changed["recordings"])

    other, cached = prepare(data, out, FeatureConfig(perception_range_m=100.0), split_file, progress=False)
    assert not cached and other["config_hash"] != first["config_hash"]
    assert all(r["key"] not in keys.values() for r in other["recordings"])


def test_train_noise_perturbs_the_train_and_val_recordings_only(short_dataset: Path, tmp_path: Path,
                                                           split_file: Path) -> None:
    clean, _ = prepare(short_dataset, tmp_path / "clean", splits_file=split_file, progress=False)
    noisy, _ = prepare(short_dataset, tmp_path / "noisy", splits_file=split_file, progress=False,
                       train_noise_m=(0.05, 0.08))
    c, n = ({r["recording_id"]: r for r in m["recordings"]} for m in (clean, noisy))
    assert n[3]["key"] == c[3]["key"] and n[1]["key"] != c[1]["key"] and n[2]["key"] != c[2]["key"]
    assert 0.05 <= n[1]["tracking_noise"]["sigma_m"] <= 0.08 and "tracking_noise" not in n[3]
    assert n[1]["tracking_noise"] != n[2]["tracking_noise"]  # drawn per recording
    assert noisy["train_noise_m"] == [0.05, 0.08] and clean["train_noise_m"] is None
    (_, clean_recs), (_, noisy_recs) = open_prepared(tmp_path / "clean"), open_prepared(tmp_path / "noisy")
    for a, b in zip(clean_recs, noisy_recs, strict=True):
        if a.split == "test":
            for name, values in a.arrays.items():
                np.testing.assert_array_equal(values, b.arrays[name])
            continue
        shift = np.asarray(b.arrays["xy"]) - np.asarray(a.arrays["xy"])  # the same rows, moved
        assert 0.03 < shift.std() < 0.12 and np.abs(shift).max() < 0.6
        lateral_clean = np.asarray(a.arrays["features"])[:, 1]
        lateral_noisy = np.asarray(b.arrays["features"])[:, 1]
        # a simulated car that keeps its lane has a lateral velocity of (almost) exactly zero; a tracked one not
        assert np.mean(np.abs(lateral_clean) < 1e-3) > 0.2 and np.mean(np.abs(lateral_noisy) < 1e-3) < 0.05
    again, cached = prepare(short_dataset, tmp_path / "noisy", splits_file=split_file, progress=False,
                            train_noise_m=(0.05, 0.08))
    assert cached and again["recordings"] == noisy["recordings"]
    assert noisy["noised_splits"] == ["train", "val"] and clean["noised_splits"] == []


def test_noise_test_perturbs_the_test_recordings_too(short_dataset: Path, tmp_path: Path, split_file: Path) -> None:
    noisy, _ = prepare(short_dataset, tmp_path / "noisy", splits_file=split_file, progress=False,
                       train_noise_m=(0.05, 0.08))
    tested, _ = prepare(short_dataset, tmp_path / "tested", splits_file=split_file, progress=False,
                        train_noise_m=(0.05, 0.08), noise_test=True)
    n, t = ({r["recording_id"]: r for r in m["recordings"]} for m in (noisy, tested))
    assert t[3]["split"] == "test" and 0.05 <= t[3]["tracking_noise"]["sigma_m"] <= 0.08
    assert t[3]["key"] != n[3]["key"] and t[1]["key"] == n[1]["key"]  # train and val draw as without it
    assert tested["noised_splits"] == ["train", "val", "test"]
    (_, noisy_recs), (_, tested_recs) = open_prepared(tmp_path / "noisy"), open_prepared(tmp_path / "tested")
    exact, perturbed = next((a, b) for a, b in zip(noisy_recs, tested_recs, strict=True) if a.split == "test")
    shift = np.asarray(perturbed.arrays["xy"]) - np.asarray(exact.arrays["xy"])
    assert 0.03 < shift.std() < 0.12
    alone = run_povl("prepare", "--data", str(short_dataset), "--out", str(tmp_path / "p"), "--noise-test")
    assert alone.returncode == 2 and "needs --train-noise" in alone.stderr and "Traceback" not in alone.stderr
    assert not (tmp_path / "p" / "manifest.json").exists()


def test_prepare_cli_and_bad_input(short_dataset: Path, tmp_path: Path) -> None:
    missing = run_povl("prepare", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "p"))
    assert missing.returncode == 2 and "Traceback" not in missing.stderr
    bad_splits = tmp_path / "bad.yaml"
    bad_splits.write_text("train: [1]\n")
    proc = run_povl("prepare", "--data", str(short_dataset), "--out", str(tmp_path / "p"), "--splits", str(bad_splits))
    assert proc.returncode == 2 and "have no split" in proc.stderr
    assert not (tmp_path / "p" / "manifest.json").exists()
    reversed_range = run_povl("prepare", "--data", str(short_dataset), "--out", str(tmp_path / "p"),
                              "--train-noise", "0.1", "0.05")
    assert reversed_range.returncode == 2 and "above MAX" in reversed_range.stderr
    assert "Traceback" not in reversed_range.stderr and not (tmp_path / "p" / "manifest.json").exists()


def test_several_dataset_folders_prepare_as_one(short_dataset: Path, tmp_path: Path, split_file: Path) -> None:
    whole, _ = prepare(short_dataset, tmp_path / "whole", splits_file=split_file, progress=False)
    parts = []
    for name, ids in (("a", (1, 2)), ("b", (3,))):
        folder = tmp_path / name
        shutil.copytree(short_dataset / "maps", folder / "maps")
        (folder / "data").mkdir()
        for rid in ids:
            for f in (short_dataset / "data").glob(f"{rid:02d}_*.csv"):
                shutil.copy(f, folder / "data" / f.name)
        parts.append(folder)
    combined, _ = prepare(parts, tmp_path / "combined", splits_file=split_file, progress=False)
    assert [(r["recording_id"], r["key"], r["split"]) for r in combined["recordings"]] == [
        (r["recording_id"], r["key"], r["split"]) for r in whole["recordings"]]
    assert combined["normalisation"] == whole["normalisation"] and combined["dataset"] == [str(p) for p in parts]
    with pytest.raises(PovlInputError, match=r"recording ids \[3\]"):
        prepare([short_dataset, parts[1]], tmp_path / "clash", splits_file=split_file, progress=False)


def test_a_folder_of_another_feature_version_is_refused_and_rebuilt(
    short_dataset: Path, tmp_path: Path, split_file: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import json

    from povl.features import cache

    first, _ = prepare(short_dataset, tmp_path / "prep", splits_file=split_file, progress=False)
    manifest_path = tmp_path / "prep" / "manifest.json"
    old = json.loads(manifest_path.read_text())
    old["feature_version"] = 1
    manifest_path.write_text(json.dumps(old))
    with pytest.raises(PovlInputError, match="feature version 1") as info:
        open_prepared(tmp_path / "prep")
    assert "\n" not in str(info.value)
    monkeypatch.setattr(cache, "FEATURE_VERSION", 99)  # another version of the features: every key changes
    again, cached = prepare(short_dataset, tmp_path / "prep", splits_file=split_file, progress=False)
    assert not cached and again["feature_version"] == 99
    assert not {r["key"] for r in again["recordings"]} & {r["key"] for r in first["recordings"]}


def test_a_recording_changed_after_prepare_is_refused_until_prepared_again(
        short_dataset: Path, tmp_path: Path, split_file: Path) -> None:
    data = tmp_path / "data_copy"
    shutil.copytree(short_dataset, data)
    out = tmp_path / "prep"
    manifest, _ = prepare(data, out, splits_file=split_file, progress=False)
    record = next(r for r in manifest["recordings"] if r["split"] == "test")
    assert len(read_source(record).tracks) > 0
    tracks = Path(record["tracks_file"])
    lines = tracks.read_text().splitlines(keepends=True)
    tracks.write_text("".join(lines[:-1]))  # a recording regenerated (or edited) after prepare
    with pytest.raises(PovlInputError, match="changed since it was prepared"):
        read_source(record)
    prepare(data, out, splits_file=split_file, progress=False)
    meta = tracks.with_name(tracks.name.replace("_tracks.csv", "_tracksMeta.csv"))
    meta.write_text(meta.read_text().replace(",car", ",Car", 1))  # any of its source files counts
    with pytest.raises(PovlInputError, match="changed since it was prepared"):
        read_source(record)
    proc = run_povl("evaluate", "--data", str(out), "--out", str(tmp_path / "eval"), "--max-samples", "200")
    assert proc.returncode == 2 and "changed since it was prepared" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "eval" / "metrics.json").exists()
    again, _ = prepare(data, out, splits_file=split_file, progress=False)
    assert len(read_source(next(r for r in again["recordings"] if r["split"] == "test")).tracks) > 0
