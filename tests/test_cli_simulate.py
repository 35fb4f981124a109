"""``povl simulate``: a real single-recording run, cached on the second call, and determinism."""

from __future__ import annotations

import json
from pathlib import Path

from povl.sim import RecordingSpec, TrafficSpec, simulate_recording
from povl.sim.benchmark import default_recordings
from tests.conftest import run_povl


def test_simulate_writes_exid_layout_and_caches(tmp_path: Path) -> None:
    out = tmp_path / "single"
    args = ["simulate", "--site", "straight-long", "--minutes", "0.5", "--out", str(out), "--json"]
    first = run_povl(*args)
    assert first.returncode == 0, first.stderr
    summary = json.loads(first.stdout)
    assert summary["cached"] is False and summary["locations"][0]["tracks"] > 10
    assert (out / "data" / "01_tracks.csv").exists()
    assert (out / "maps" / "lanelet2" / "1_straight-long.osm").exists()
    assert (out / "maps" / "sites" / "1_straight-long.yaml").exists()
    manifest = json.loads((out / "benchmark.json").read_text())
    assert set(manifest["file_sha256"]) == set(manifest["recordings"][0]["files"])
    second = run_povl(*args)
    assert second.returncode == 0 and json.loads(second.stdout)["cached"] is True
    inspect = run_povl("inspect", str(out / "data" / "01_tracks.csv"))
    assert inspect.returncode == 0 and json.loads(inspect.stdout)["tracks"] == summary["locations"][0]["tracks"]


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    spec = RecordingSpec(7, "short-merge", TrafficSpec(1200.0, 600.0), duration_s=20.0, seed=5)
    simulate_recording(spec, tmp_path / "a")
    simulate_recording(spec, tmp_path / "b")
    for name in ("07_tracks.csv", "07_tracksMeta.csv", "07_recordingMeta.csv"):
        assert (tmp_path / "a" / "data" / name).read_bytes() == (tmp_path / "b" / "data" / name).read_bytes()
    osm = "maps/lanelet2/3_short-merge.osm"
    assert (tmp_path / "a" / osm).read_bytes() == (tmp_path / "b" / osm).read_bytes()


def test_default_benchmark_is_split_by_recording() -> None:
    specs = default_recordings()
    assert len({s.site for s in specs}) == 3
    for site in {s.site for s in specs}:
        splits = sorted(s.split for s in specs if s.site == site)
        assert splits == ["test", "train", "train", "train", "val"]
    assert len({s.recording_id for s in specs}) == len(specs)
    flows = sorted(s.traffic.main_flow for s in specs if s.site == "straight-long")
    assert flows[0] < 800 < 1700 < flows[-1], "demand spans free flow to congested"


def test_simulate_drives_a_recording_with_the_calibrated_population(tmp_path: Path) -> None:
    from povl.sim.traffic import CALIBRATED_DRIVERS, TrafficSpec

    out = tmp_path / "calibrated"
    args = ["simulate", "--site", "short-merge", "--minutes", "0.5", "--drivers", "calibrated", "--id-offset", "80",
            "--out", str(out), "--json"]
    done = run_povl(*args)
    assert done.returncode == 0, done.stderr
    manifest = json.loads((out / "benchmark.json").read_text())
    (record,) = manifest["config"]["recordings"]
    assert record["recording_id"] == 81 and (out / "data" / "81_tracks.csv").is_file()
    assert TrafficSpec.from_json(record["traffic"]).drivers == CALIBRATED_DRIVERS
    for bad in (["--wide", "1", "--drivers", "calibrated"], ["--id-offset", "90"],
                ["--site", "exit", "--seed-offset", "7000"], ["--wide", "2", "--seed-offset", "1"]):
        refused = run_povl("simulate", *bad, "--out", str(tmp_path / "refused"))
        assert refused.returncode == 2 and "Traceback" not in refused.stderr
        assert not (tmp_path / "refused").exists()
