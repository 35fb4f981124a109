"""Shared fixtures: short real SUMO simulations of every site, written in exiD format."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from povl.sim import SITES, RecordingSpec, TrafficSpec, generate_benchmark

REPO = Path(__file__).resolve().parents[1]
SHORT_SPECS = [
    RecordingSpec(i + 1, name, TrafficSpec(main_flow=1500.0, ramp_flow=900.0), duration_s=60.0, seed=11 + i)
    for i, name in enumerate(SITES)
]
RAMP_SPECS = [
    RecordingSpec(1, "weaving", TrafficSpec(main_flow=1400.0, ramp_flow=800.0), duration_s=60.0, seed=21),
    RecordingSpec(2, "exit", TrafficSpec(main_flow=1500.0, ramp_flow=600.0), duration_s=60.0, seed=22),
]


@pytest.fixture(scope="session")
def ramp_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One 60-second recording of each interchange site (weaving section, exit), generated once per session."""
    out = tmp_path_factory.mktemp("ramp_dataset")
    generate_benchmark(out, RAMP_SPECS, workers=min(2, os.cpu_count() or 1), progress=False)
    return out


@pytest.fixture(scope="session")
def short_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One 60-second recording per site (heavy slip-road demand), generated once per test session."""
    out = tmp_path_factory.mktemp("short_dataset")
    generate_benchmark(out, SHORT_SPECS, workers=min(2, os.cpu_count() or 1), progress=False)
    return out


def run_povl(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """Run the ``povl`` command line in a subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "povl", *args], capture_output=True, text=True, cwd=cwd, check=False
    )


@pytest.fixture(scope="session")
def short_prepared(short_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The short dataset prepared with recordings 1-2 for training and 3 for validation and testing."""
    from povl.features import prepare

    out = tmp_path_factory.mktemp("short_prepared")
    splits = out / "splits.yaml"
    splits.write_text("train: [1]\nval: [2]\ntest: [3]\n")
    prepare(short_dataset, out / "prepared", splits_file=splits, workers=1, progress=False)
    return out / "prepared"


@pytest.fixture(scope="session")
def small_checkpoint() -> Path:
    """The committed ``small`` POVL checkpoint, trained on the default benchmark."""
    folder = Path(__file__).resolve().parents[1] / "checkpoints" / "small"
    assert (folder / "config.json").is_file(), "checkpoints/small is part of the repository"
    return folder


@pytest.fixture(scope="session")
def test_scene(short_prepared: Path):  # -> RecordingScene
    """The scene of the short dataset's test recording (its main carriageway)."""
    from povl.closed_loop.scenarios import load_scene
    from povl.features import open_prepared

    manifest, recordings = open_prepared(short_prepared)
    record = next(r for r in manifest["recordings"] if r["split"] == "test")
    prepared = next(r for r in recordings if r.recording_id == record["recording_id"])
    return load_scene(prepared, record, 0.2)
