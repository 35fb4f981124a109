"""The prepared folder holds what the closed loop replays, so a study never reads a raw recording."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import povl.closed_loop.scenarios as scenarios_module
from povl.closed_loop.scenarios import load_scene
from povl.features import open_prepared
from povl.features.cache import REPLAY_ARRAYS
from tests import test_online


def _assert_cached_scenes_equal_source_scenes(prepared_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    manifest, recordings = open_prepared(prepared_dir)
    records = {r["recording_id"]: r for r in manifest["recordings"]}
    for prepared in recordings:
        assert prepared.road is not None and all(name in prepared.arrays for name in REPLAY_ARRAYS)
        record = records[prepared.recording_id]
        key = int(np.asarray(prepared.arrays["direction"])[0])
        from_source = load_scene(dataclasses.replace(prepared, road=None), record, 0.2, key)

        def no_raw_reads(_: dict) -> None:
            raise AssertionError("the raw recording was read")

        with monkeypatch.context() as patch:
            patch.setattr(scenarios_module, "read_source", no_raw_reads)
            cached = load_scene(prepared, record, 0.2, key)
        for name in ("kinematics", "lanelet", "length", "width", "s", "d", "vs", "vd", "track_id", "step"):
            np.testing.assert_array_equal(getattr(cached, name), getattr(from_source, name), err_msg=name)
        np.testing.assert_array_equal(cached.road.boundaries, from_source.road.boundaries)
        assert [r.name for r in cached.road.ramps] == [r.name for r in from_source.road.ramps]
        assert sorted(cached.roads.roads) == sorted(from_source.roads.roads)
        np.testing.assert_array_equal(cached.roads.lanelets, from_source.roads.lanelets)


def test_a_scene_from_the_replay_arrays_equals_one_read_from_the_source(short_prepared: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    _assert_cached_scenes_equal_source_scenes(short_prepared, monkeypatch)


highd_dataset = test_online.highd_dataset  # the module's fixture, shared


@test_online.needs_highd
def test_the_same_on_a_highd_recording(highd_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from povl.features import prepare

    splits = tmp_path / "splits.yaml"
    splits.write_text("train: []\nval: []\ntest: [1]\n")
    prepare(highd_dataset, tmp_path / "prepared", splits_file=splits, workers=1, progress=False)
    _assert_cached_scenes_equal_source_scenes(tmp_path / "prepared", monkeypatch)
