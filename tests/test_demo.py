"""``povl demo`` end to end on short real SUMO recordings with the tiny preset: report, reuse, resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from povl.report import FIGURES, REACTIVE_FIGURE
from tests.conftest import run_povl

DEMO_ARGS = ("--preset", "tiny", "--iterations", "80", "--val-every", "20", "--eval-samples", "2000",
             "--plan-scenarios", "2", "--reactive-scenarios", "1", "--workers", "2")


def _demo_command(out: Path, data: Path, splits: Path) -> list[str]:
    return ["demo", "--out", str(out), "--data", str(data), "--splits", str(splits), *DEMO_ARGS]


@pytest.fixture(scope="module")
def splits(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("demo-splits") / "splits.yaml"
    path.write_text("train: [1]\nval: [2]\ntest: [3]\n")
    return path


@pytest.fixture(scope="module")
def demo_run(short_dataset: Path, splits: Path, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("demo") / "run"
    first = run_povl(*_demo_command(out, short_dataset, splits))
    first_timings = json.loads((out / "timings.json").read_text()) if first.returncode == 0 else None
    second = run_povl(*_demo_command(out, short_dataset, splits))
    return out, first, first_timings, second


def _results(out: Path) -> tuple[dict, list, list]:
    evaluation = json.loads((out / "evaluation" / "metrics.json").read_text())
    planning = json.loads((out / "planning" / "metrics.json").read_text())
    outcomes = [{k: v for k, v in row.items() if not k.endswith("_ms")} for row in planning["summary"]]  # not timings
    return evaluation["models"], planning["table_ii"], outcomes


def test_demo_report_holds_every_table_and_figure(demo_run) -> None:
    out, first, timings, _ = demo_run
    assert first.returncode == 0, first.stderr[-2000:]
    assert [s["stage"] for s in timings["stages"]] == ["simulate", "prepare", "train", "evaluate", "plan", "plan-sumo",
                                                       "view"]
    assert all(s["status"] in ("ran", "skipped (given data)") for s in timings["stages"])
    markdown = (out / "report.md").read_text()
    for heading in ("## Stages", "## Trajectory prediction", "## Merging with the MPC planner",
                    "## Merging among reacting drivers (SUMO world)", "## Views"):
        assert heading in markdown
    assert "RMSE" in markdown and "POVL" in markdown and "(CV−POVL)/CV" in markdown and "solver_failures" in markdown
    for rel, _ in (*FIGURES, REACTIVE_FIGURE):
        assert f"]({rel})" in markdown and (out / rel).read_bytes()[:4] == b"\x89PNG"
    page = (out / "report.html").read_text()
    # stages, prediction (cumulative, at-step), then in each world Table II, closed-loop outcomes,
    # gap decisions against the oracle, paired CV − POVL, planning summary, merges per density stratum
    assert page.count("<table>") == 3 + 2 * 6
    assert page.count("data:image/png;base64,") == len(FIGURES) + 1
    views = json.loads((out / "views" / "index.json").read_text())["views"]
    assert len(views) == 1 and f"]({views[0]})" in markdown and f'href="{views[0]}"' in page
    assert "povl-data" in (out / views[0]).read_text()
    reactive = json.loads((out / "planning-sumo" / "metrics.json").read_text())
    assert reactive["world"] == "sumo" and reactive["forecasters"] == ["CV", "POVL"]


def test_demo_trains_on_tracking_noise(demo_run) -> None:
    out, first, _, _ = demo_run
    assert first.returncode == 0, first.stderr[-2000:]
    noisy = json.loads((out / "prepared-train-noise" / "manifest.json").read_text())
    exact = json.loads((out / "prepared" / "manifest.json").read_text())
    assert noisy["train_noise_m"] == [0.03, 0.10]
    trained_on = json.loads((out / "train" / "best" / "config.json").read_text())["data_recordings"]
    assert trained_on == {str(r["recording_id"]): r["key"] for r in noisy["recordings"]}
    exact_keys = {r["recording_id"]: r["key"] for r in exact["recordings"]}
    for record in noisy["recordings"]:  # train and val recordings carry the noise, the test recording not
        assert (record["key"] == exact_keys[record["recording_id"]]) == (record["split"] == "test")
        assert (record.get("tracking_noise") is not None) == (record["split"] != "test")


def test_second_demo_run_reuses_every_stage(demo_run) -> None:
    out, _, _, second = demo_run
    assert second.returncode == 0, second.stderr[-2000:]
    stages = {s["stage"]: s["status"] for s in json.loads((out / "timings.json").read_text())["stages"]}
    assert stages == {"simulate": "skipped (given data)", "prepare": "cached", "train": "reused",
                      "evaluate": "reused", "plan": "reused", "plan-sumo": "reused", "view": "reused"}


def test_interrupted_demo_resumes_to_the_same_results(demo_run, short_dataset: Path, splits: Path,
                                                      tmp_path: Path) -> None:
    reference, first, _, _ = demo_run
    assert first.returncode == 0
    out = tmp_path / "run"
    command = [sys.executable, "-m", "povl", *_demo_command(out, short_dataset, splits)]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 300
    while not (out / "train" / "last" / "config.json").exists() and process.poll() is None:
        assert time.monotonic() < deadline, "training never wrote a checkpoint"
        time.sleep(0.02)
    os.killpg(process.pid, signal.SIGKILL)  # mid-training, with a checkpoint on disk
    process.wait()
    assert not (out / "stages" / "plan.json").exists(), "the demo was interrupted before it finished"
    rerun = run_povl(*_demo_command(out, short_dataset, splits))
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert _results(out) == _results(reference)


def test_a_checkpoint_is_reused_only_for_the_recordings_and_preset_it_was_trained_on(
        demo_run, short_dataset: Path, short_prepared: Path, splits: Path, tmp_path: Path) -> None:
    from povl.defaults import DEFAULT_TRAIN_NOISE_M
    from povl.demo import _checkpoint_matches
    from povl.features import prepare

    out, first, _, _ = demo_run
    assert first.returncode == 0
    best = out / "train" / "best"
    own = json.loads((out / "prepared-train-noise" / "manifest.json").read_text())
    assert _checkpoint_matches(best, own, "tiny")
    assert not _checkpoint_matches(best, own, "small")
    exact = json.loads((short_prepared / "manifest.json").read_text())
    assert not _checkpoint_matches(best, exact, "tiny"), "trained on the augmented recordings, not these"
    elsewhere, _ = prepare(short_dataset, tmp_path / "prepared", splits_file=splits, progress=False,
                           train_noise_m=DEFAULT_TRAIN_NOISE_M)  # the same recordings and noise, another folder
    assert _checkpoint_matches(best, elsewhere, "tiny"), "keys do not depend on paths"
    changed = {**own, "recordings": [{**r, "key": "0" * 16} if i == 0 else r for i, r in enumerate(own["recordings"])]}
    assert not _checkpoint_matches(best, changed, "tiny")
