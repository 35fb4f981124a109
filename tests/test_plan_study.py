"""The closed-loop planning study on real short SUMO recordings: scenarios, forecasts, the study's outputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from povl.closed_loop.forecasters import GroundTruthForecaster, ModelForecaster, NoisyGroundTruthForecaster
from povl.closed_loop.perception import Perceived, Perception, recorded_ego
from povl.closed_loop.scenario_runner import ClosedLoop
from povl.closed_loop.scenarios import RecordingScene, find_merge_scenarios, find_scenarios
from povl.closed_loop.world import Snapshot
from povl.features import FeatureConfig, open_prepared
from povl.models import KinematicPredictor
from povl.study.comparisons import PAIRED_METRICS
from povl.study.runner import run_study
from povl.study.summaries import DISTANCE_BINS_M
from tests.conftest import run_povl


def test_scenarios_start_on_the_acceleration_lane_and_the_vehicle_merges_later(test_scene: RecordingScene) -> None:
    scenarios = find_scenarios(test_scene, (0, 5))
    assert scenarios, "the heavy-ramp test recording has merging vehicles"
    road = test_scene.road
    track_id = np.asarray(test_scene.arrays["track_id"])
    for sc in scenarios:
        assert (sc.road_key, sc.ramp) == (0, "entry-1")
        assert track_id[sc.start_row] == sc.track_id
        assert road.slot_of(test_scene.s[sc.start_row : sc.start_row + 1],
                            test_scene.d[sc.start_row : sc.start_row + 1])[0] == 0
        assert road.ramps[0].lane_range[0] <= test_scene.s[sc.start_row] <= road.ramps[0].lane_range[1]
        later = np.flatnonzero(track_id == sc.track_id)
        later = later[later > sc.start_row]
        assert (road.slot_of(test_scene.s[later], test_scene.d[later]) >= 1).any()
    firsts = {sc.track_id: sc.start_step for sc in scenarios if sc.start_offset == 0}
    for sc in scenarios:
        if sc.start_offset == 5 and sc.track_id in firsts:
            assert sc.start_step == firsts[sc.track_id] + 5


def _perceive_from(scene: RecordingScene, ego_row: int, steps: int, view: float = 1e6,
                   occlusion: bool = False) -> Perceived:
    """The perception of the vehicle at ``ego_row`` over its last ``steps`` recorded steps, at its recorded motion."""
    track_id = int(np.asarray(scene.arrays["track_id"])[ego_row])
    step = int(np.asarray(scene.arrays["step"])[ego_row])
    perception = Perception(scene, FeatureConfig(), track_id, (float(scene.length[ego_row]),
                                                              float(scene.width[ego_row])), view, occlusion)
    for back in range(steps - 1, -1, -1):
        seen = perception.observe(step - back, Snapshot.of_rows(scene, scene.rows_at(step - back)),
                                  recorded_ego(scene, ego_row - back))
    return seen


def test_perception_with_the_recorded_vehicle_as_ev_sees_the_prepared_features(test_scene: RecordingScene) -> None:
    ego_row = int(np.flatnonzero(test_scene.segment_position == 20)[0])
    seen = _perceive_from(test_scene, ego_row, 15)
    assert len(seen.rows) >= 5
    np.testing.assert_allclose(seen.observations.features[seen.index],
                               np.asarray(test_scene.arrays["features"])[seen.rows], atol=1e-4)
    # each vehicle's observation started when it came into view (or appeared), at most 15 steps ago
    expected = np.minimum(test_scene.segment_position[seen.rows] + 1, 15)
    np.testing.assert_array_equal(seen.lengths, expected)
    near = _perceive_from(test_scene, ego_row, 15, view=60.0)
    k = test_scene.kinematics
    assert (np.hypot(k[near.rows, 0] - k[ego_row, 0], k[near.rows, 1] - k[ego_row, 1]) <= 60.0).all()
    assert len(near.rows) < len(seen.rows)
    # with occlusion the EV sees fewer, and a vehicle that comes out from behind another starts a new observation
    hidden = _perceive_from(test_scene, ego_row, 15, occlusion=True)
    assert set(hidden.rows) < set(seen.rows)
    assert (hidden.lengths <= seen.lengths[np.isin(seen.rows, hidden.rows)]).all()


def test_ground_truth_forecast_is_the_recorded_future_and_cv_matches_it_at_first(test_scene: RecordingScene) -> None:
    seg = np.asarray(test_scene.arrays["segment"])
    ego_row = int(np.flatnonzero(test_scene.segment_position == 20)[0])
    seen = _perceive_from(test_scene, ego_row, 5)
    rows = seen.rows
    full = (rows + 25 < len(seg)) & (seg[np.minimum(rows + 25, len(seg) - 1)] == seg[rows])
    assert full.sum() >= 3
    truth = GroundTruthForecaster(25).forecast(test_scene, seen)
    gt = truth.positions
    np.testing.assert_array_equal(gt[full, 9, 0], test_scene.s[rows[full] + 10])
    np.testing.assert_array_equal(gt[full, 24, 1], test_scene.d[rows[full] + 25])
    assert (truth.sigma == 0).all()
    cv_forecast = ModelForecaster(KinematicPredictor("cv", 25, 0.2, sigma=np.full((25, 2), 0.3)),
                                  FeatureConfig()).forecast(test_scene, seen)
    cv = cv_forecast.positions
    assert np.isfinite(cv).all()
    assert np.abs(cv[full, 0] - gt[full, 0]).max() < 0.5, "one step ahead constant velocity is within 0.5 m"
    np.testing.assert_allclose(cv_forecast.sigma, 0.3)
    noisy = NoisyGroundTruthForecaster(25, 1.0).forecast(test_scene, seen)
    offset = noisy.positions - gt
    np.testing.assert_allclose(offset, np.broadcast_to(offset[:, :1], offset.shape), atol=1e-9)
    assert 0.4 < np.std(offset[:, 0]) < 1.8 and (noisy.sigma == 1.0).all()
    np.testing.assert_array_equal(noisy.positions, NoisyGroundTruthForecaster(25, 1.0).forecast(test_scene, seen)
                                  .positions)


def test_closed_loop_is_finite_deterministic_and_scored(test_scene: RecordingScene) -> None:
    scenario = find_scenarios(test_scene, (0,))[0]
    loop = ClosedLoop()
    first = loop.run(test_scene, scenario, GroundTruthForecaster(25))
    again = loop.run(test_scene, scenario, GroundTruthForecaster(25))
    assert len(first.controls) == 25 and np.isfinite(first.states).all() and np.isfinite(first.controls).all()
    np.testing.assert_array_equal(first.states, again.states)
    assert (first.ittc >= 0).all() and (first.clearance >= 0).all()
    # the EV moves forward, never backwards, and stays on the road
    assert first.states[-1, 0] > first.states[0, 0] + 20.0 and not first.off_road.any()
    assert (first.states[:, 1] >= 0).all()
    assert first.plan_time_s.shape == (25,) and (first.plan_time_s >= first.solve_time_s).all()
    assert first.step_time_s.shape == (25,) and (first.step_time_s >= first.plan_time_s).all(), \
        "the EV's whole step holds its plan() call"


def test_with_a_perfect_forecast_the_ev_is_never_at_fault(test_scene: RecordingScene) -> None:
    """Every scenario of the heavy-ramp test recording with GT forecasts: no at-fault contact, no road departure."""
    loop = ClosedLoop()
    traces = [loop.run(test_scene, sc, GroundTruthForecaster(25)) for sc in find_scenarios(test_scene, (0, 10))]
    assert len(traces) >= 4
    assert not any(t.at_fault.any() for t in traces)
    assert not any(t.off_road.any() for t in traces)
    assert all((t.states[:, 1] >= 0).all() for t in traces)
    assert sum(t.merged for t in traces) >= 1, "it does merge"


def test_povl_plan_writes_table_ii_outcomes_and_figures(short_prepared: Path, small_checkpoint: Path,
                                                        tmp_path: Path) -> None:
    out = tmp_path / "planning"
    metrics = run_study(short_prepared, out, small_checkpoint, (0, 5), max_scenarios=3, workers=2)
    assert metrics["forecasters"] == ["GT", "CV", "POVL"]
    assert [r["plan_distance_below_m"] for r in metrics["table_ii"]] == [*DISTANCE_BINS_M, "all"]
    everything = metrics["table_ii"][-1]
    for key in ("ittc", "jerk", "force_kN"):
        for name in ("GT", "CV", "POVL"):
            assert np.isfinite(everything[f"{key}_{name}"])
        cv, povl = everything[f"{key}_CV"], everything[f"{key}_POVL"]
        assert everything[f"{key}_improvement_%"] == pytest.approx(100 * (cv - povl) / cv)
    for row in metrics["summary"]:
        assert row["scenarios"] == metrics["scenarios"] <= 3
        assert row["solver_failures"] <= 0.2 * row["steps"]
        assert row["at_fault"] + row["not_at_fault"] == row["collisions"]
        assert row["plan_median_ms"] >= row["solve_median_ms"] > 0
    strata = metrics["merges_by_density"]
    assert sum(r["scenarios"] for r in strata) == metrics["scenarios"]
    assert json.loads((out / "metrics.json").read_text())["scenarios"] == metrics["scenarios"]
    table = (out / "table.md").read_text()
    assert "(CV−POVL)/CV" in table and "3 m" in table and "plan_median_ms" in table and "recorded drivers" in table
    for name in ("plan_scenario.png", "plan_controls.png", "potential_field.png"):
        assert (out / "figures" / name).read_bytes()[:4] == b"\x89PNG"
    steps = (out / "steps.csv").read_text().splitlines()
    assert len(steps) == 1 + sum(r["steps"] for r in metrics["summary"])


def test_merge_scenarios_contain_the_merge_and_the_study_resumes(short_prepared: Path, small_checkpoint: Path,
                                                                 tmp_path: Path, test_scene: RecordingScene) -> None:
    scenarios = find_merge_scenarios(test_scene)
    assert scenarios
    for sc in scenarios:
        assert sc.start_step <= sc.recorded_merge_step <= sc.start_step + 20, "starts at most 4 s before the merge"
        assert sc.steps == 100 and sc.after_merge == 25
    out = tmp_path / "planning"
    fixed = small_checkpoint.parent / "small-fixed15"
    metrics = run_study(short_prepared, out, small_checkpoint, None, max_scenarios=2, workers=1,
                        fixed_checkpoint=fixed, noise_levels=(1.0,), figures=False, log_steps=True)
    assert metrics["scenario_kind"] == "merge"
    logs = sorted((out / "log").glob("*.npz"))
    assert len(logs) == 2
    with np.load(logs[0], allow_pickle=False) as log:
        assert list(log["forecasters"]) == ["GT", "GT+1m", "CV", "POVL", "FL"]
        k = len(log["CV/controls"])
        assert log["CV/ev_states"].shape == (k + 1, 6) and log["CV/plans"].shape == (k, 26, 6)
        assert log["CV/forecast"].shape[::2] == (k, 25) and log["CV/track_id"].shape[0] == k
        seen = log["GT/track_id"] >= 0
        assert seen.any() and np.isfinite(log["GT/forecast"][seen]).all()
    assert metrics["forecasters"] == ["GT", "GT+1m", "CV", "POVL", "FL"]
    stored = sorted((out / "scenarios").glob("*.json"))
    assert len(stored) == metrics["scenarios"] == 2
    outcomes = {r["forecaster"]: r for r in metrics["closed_loop"]}
    assert outcomes["GT"]["at_fault"] == 0
    paired = metrics["paired"]["CV-POVL"]
    everything = [r for r in paired if r["stratum"] == "all"]
    assert {r["metric"] for r in everything} == {label for _, label in PAIRED_METRICS}
    for row in everything:
        assert row["scenarios"] <= 2 and row["vehicles"] <= row["scenarios"]
        if row["scenarios"]:
            assert row["ci95"][0] <= row["mean"] <= row["ci95"][1]
    assert {r["metric"]: r["scenarios"] for r in everything}["at-fault collision rate"] == 2
    assert outcomes["GT"]["gap_checks"] > 0, "the EV decided on gaps"
    assert outcomes["GT"]["unsafe_accepts"] == outcomes["GT"]["lost_chances"] == 0, "GT decides as the oracle"
    assert metrics["sensitivity"]["order"] == ["GT", "GT+1m", "CV"]
    # a rerun with the same settings reads the stored results instead of planning again
    for path in stored:
        payload = json.loads(path.read_text())
        payload["results"][0]["distance_m"] = -1.0
        path.write_text(json.dumps(payload))
    again = run_study(short_prepared, out, small_checkpoint, None, max_scenarios=2, workers=1,
                      fixed_checkpoint=fixed, noise_levels=(1.0,), figures=False, log_steps=True)
    assert again["closed_loop"][0]["distance_mean_m"] == -1.0
    table = (out / "table.md").read_text()
    assert "Paired per-scenario differences CV − POVL" in table and "Sensitivity check" in table
    from povl.study.markdown import split_row

    paired = table.split("Paired per-scenario differences CV − POVL")[1].split("\n\n")[1].splitlines()
    widths = {len(split_row(line)) for line in paired}
    assert widths == {2 + len(PAIRED_METRICS)}, f"a row of the paired table lost a cell (a '|' in a header): {paired}"
    assert "mean |jerk| [m/s³]" in split_row(paired[0])


def test_povl_plan_no_gap_choice_runs_the_fixed_rule(short_prepared: Path, tmp_path: Path) -> None:
    """--no-gap-choice reaches the planner's settings (so its results are stored as their own) and plans."""
    fixed, chosen = tmp_path / "fixed", tmp_path / "chosen"
    for out, flags in ((fixed, ["--no-gap-choice"]), (chosen, [])):
        result = run_povl("plan", "--data", str(short_prepared), "--no-model", "--max-scenarios", "1", "--workers", "1",
                          "--out", str(out), *flags)
        assert result.returncode == 0, result.stderr
    study = {out: json.loads((out / "study.json").read_text()) for out in (fixed, chosen)}
    assert study[fixed]["params"]["gap"]["choose_gap"] is False and study[chosen]["params"]["gap"]["choose_gap"]
    for out in (fixed, chosen):
        assert {r["forecaster"] for r in json.loads(next((out / "scenarios").glob("*.json")).read_text())["results"]} \
            == {"GT", "CV"}


def test_povl_plan_recently_observed_only_runs_the_stratum_alone(short_prepared: Path, tmp_path: Path) -> None:
    """--recently-observed-only plans exactly the scenarios of the stratum among those --max-scenarios picks
    (decided by a replay of the recording, no forecaster), each flagged recently observed."""
    from povl.closed_loop.params import ClosedLoopParams
    from povl.closed_loop.recency import recently_observed
    from povl.closed_loop.scenarios import load_scene
    from povl.study.runner import scenarios_of

    picked = scenarios_of(short_prepared, None, 6)
    manifest, recordings = open_prepared(short_prepared)
    loop = ClosedLoop(ClosedLoopParams(perception_range=20.0), FeatureConfig.from_json(manifest["config"]))
    scene = load_scene(recordings[-1], manifest["recordings"][-1], 0.2)
    expected = {(s.track_id, s.start_step) for s in picked if recently_observed(loop, scene, s)}
    assert 0 < len(expected) < len(picked), "the short recording at a 20-m range has both kinds"
    out = tmp_path / "recent"
    result = run_povl("plan", "--data", str(short_prepared), "--no-model", "--max-scenarios", "6", "--workers", "1",
                      "--perception-range", "20", "--recently-observed-only", "--out", str(out))
    assert result.returncode == 0, result.stderr
    import pandas as pd

    table = pd.read_csv(out / "scenarios.csv")
    assert set(zip(table.track_id, table.start_step, strict=True)) == expected
    assert table.recently_observed.all()


def test_povl_plan_rejects_bad_flags(short_prepared: Path, tmp_path: Path) -> None:
    result = run_povl("plan", "--data", str(short_prepared), "--start-offsets", "0,x", "--out", str(tmp_path))
    assert result.returncode == 2 and "start-offsets" in result.stderr and "Traceback" not in result.stderr
    result = run_povl("plan", "--data", str(short_prepared), "--model", str(tmp_path / "missing"),
                      "--out", str(tmp_path))
    assert result.returncode == 2 and "checkpoint" in result.stderr and "Traceback" not in result.stderr
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "config.json").write_text("{not json")
    result = run_povl("plan", "--data", str(short_prepared), "--model", str(corrupt), "--out", str(tmp_path))
    assert result.returncode == 2 and "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "table.md").exists()
    result = run_povl("plan", "--data", str(short_prepared), "--perception-range", "5", "--out", str(tmp_path))
    assert result.returncode == 2 and "perception-range" in result.stderr and "Traceback" not in result.stderr
    result = run_povl("plan", "--data", str(short_prepared), "--self-check", "--world", "sumo", "--out", str(tmp_path))
    assert result.returncode == 2 and "self-check" in result.stderr and "Traceback" not in result.stderr


def test_feature_config_of_the_prepared_folder_matches_the_planning_rate(short_prepared: Path) -> None:
    manifest, _ = open_prepared(short_prepared)
    config = FeatureConfig.from_json(manifest["config"])
    assert 1.0 / config.sample_rate_hz == pytest.approx(ClosedLoop().params.mpc.dt)


@pytest.mark.parametrize("record", [False, True])
def test_a_trace_crosses_the_fork_pipe_unchanged_without_pickle(test_scene: RecordingScene, record: bool) -> None:
    from dataclasses import fields

    from povl.closed_loop.trace_transport import error_bytes, read_trace, trace_bytes

    scenario = find_merge_scenarios(test_scene)[0]
    trace = ClosedLoop().run(test_scene, scenario, GroundTruthForecaster(25), record=record)
    back, carried = read_trace(trace_bytes(trace, {"next_id": 7}))
    assert carried == {"next_id": 7}
    for f in fields(trace):
        a, b = getattr(trace, f.name), getattr(back, f.name)
        if f.name == "perceived":
            assert len(a) == len(b) == (len(trace.controls) if record else 0)
            for x, y in zip(a, b, strict=True):
                np.testing.assert_array_equal(x.kinematics, y.kinematics)
                np.testing.assert_array_equal(x.track_id, y.track_id)
                np.testing.assert_array_equal(x.s, y.s)
        elif isinstance(a, list | np.ndarray):
            assert len(a) == len(b), f.name
            for x, y in zip(np.asarray(a, dtype=object) if isinstance(a, list) else [a], b if isinstance(a, list)
                            else [b], strict=True):
                np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert a == b, f.name
    error, none = read_trace(error_bytes(ValueError("bad")))
    assert error == {"type": "ValueError", "message": "bad"} and none == {}


def test_the_paper_protocol_bins_by_the_farthest_nearby_vehicle(short_prepared: Path, small_checkpoint: Path,
                                                                tmp_path: Path) -> None:
    from povl.study.config import planner_settings

    out = tmp_path / "paper"
    metrics = run_study(short_prepared, out, small_checkpoint, (0, 5), max_scenarios=2, workers=1, figures=False,
                        params=planner_settings(mode="paper"))
    for nearest, farthest in zip(metrics["table_ii"], metrics["table_ii_paper"], strict=True):
        for name in ("GT", "CV", "POVL"):
            # every nearby vehicle within D means the nearest one is: never more steps in a paper bin
            assert farthest[f"steps_{name}"] <= nearest[f"steps_{name}"]
            assert farthest[f"ittc_{name}"] >= 0.0 or not farthest[f"steps_{name}"]
    assert metrics["table_ii_paper"][-1]["steps_CV"] == metrics["table_ii"][-1]["steps_CV"]
    assert 0.0 <= metrics["table_ii_paper"][-1]["ittc_CV"] < 1.0  # a mean of centre-distance iTTCs
    outcomes = {r["forecaster"]: r for r in metrics["closed_loop"]}
    assert outcomes["CV"]["gap_checks"] == 0, "the paper's planner has no gap acceptance"
    assert "Table II by the paper's protocol" in (out / "table.md").read_text()
