"""The EV's gap decisions judged against the oracle given the true futures, on real replayed scenarios."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from povl.closed_loop.decisions import _RealisedFutures, gap_decisions
from povl.closed_loop.forecasters import Forecast, GroundTruthForecaster, recorded_future
from povl.closed_loop.perception import Perceived
from povl.closed_loop.scenario_log import ScenarioLog
from povl.closed_loop.scenario_runner import ClosedLoop
from povl.closed_loop.scenarios import RecordingScene, find_scenarios
from povl.closed_loop.scoring import trace_of
from povl.study.comparisons import DRAC_CONFLICT
from povl.study.summaries import scenario_table, summarise_trace


class DoubtfulGroundTruth(GroundTruthForecaster):
    """The recorded future, reported with a 1-km standard deviation: no gap is ever wide enough."""

    name = "doubtful GT"

    def forecast(self, scene: RecordingScene, perceived: Perceived) -> Forecast:
        exact = super().forecast(scene, perceived)
        return Forecast(exact.positions, np.full_like(exact.positions, 1000.0))


@pytest.fixture(scope="module")
def scene(test_scene: RecordingScene) -> RecordingScene:
    return test_scene


@pytest.fixture(scope="module")
def gt_logs(scene: RecordingScene) -> list[ScenarioLog]:
    loop = ClosedLoop()
    return [loop.run_log(scene, sc, GroundTruthForecaster(25)) for sc in find_scenarios(scene, (0, 10))]


def test_with_the_true_futures_the_ev_decides_as_the_oracle_at_every_step(scene: RecordingScene,
                                                                          gt_logs: list[ScenarioLog]) -> None:
    params = ClosedLoop().params.planner()
    decisions = [gap_decisions(log, scene, params) for log in gt_logs]
    assert sum(int(d.checked.sum()) for d in decisions) >= 10, "the scenarios decide on gaps"
    assert any(d.accepted.any() for d in decisions), "and some gap is accepted"
    for d in decisions:
        np.testing.assert_array_equal(d.oracle_known, d.checked)  # replay: the recorded future is always there
        np.testing.assert_array_equal(d.oracle_accepted, d.accepted)
        assert d.unsafe_accepts == 0 and d.lost_chances == 0


def test_a_forecaster_that_doubts_everything_loses_the_chances_the_oracle_takes(scene: RecordingScene,
                                                                               gt_logs: list[ScenarioLog]) -> None:
    loop = ClosedLoop()
    params = loop.params.planner()
    taken = [log.scenario for log in gt_logs if gap_decisions(log, scene, params).accepted.any()]
    assert taken
    lost = 0
    for scenario in taken:
        d = gap_decisions(loop.run_log(scene, scenario, DoubtfulGroundTruth(25)), scene, params)
        assert d.unsafe_accepts == 0
        lost += d.lost_chances
    assert lost >= len(taken), "every scenario in which the oracle merged has at least one lost chance"


def test_the_futures_realised_in_the_log_are_the_recorded_ones_in_replay(scene: RecordingScene,
                                                                         gt_logs: list[ScenarioLog]) -> None:
    log = ClosedLoop().run_log(scene, replace(gt_logs[0].scenario, steps=60), GroundTruthForecaster(25))
    assert len(log.steps) > 25
    realised = _RealisedFutures(log, 25, 0.2)
    compared = 0
    for k in range(len(log.steps) - 25):
        seen = log.steps[k].perceived
        future = realised.after(k, seen.track_id, np.stack([seen.s, seen.d], 1), np.stack([seen.vs, seen.vd], 1))
        np.testing.assert_allclose(future, recorded_future(scene, seen.rows, 25), atol=1e-9)
        compared += len(seen)
    assert compared > 0
    # judged as a reactive world's log, the oracle decides as it does on the recorded futures
    params = ClosedLoop().params.planner()
    as_replay, as_reactive = gap_decisions(log, scene, params), gap_decisions(replace(log, world="sumo"), scene, params)
    known = as_reactive.oracle_known
    assert known.any()
    assert (known <= as_replay.oracle_known).all()
    np.testing.assert_array_equal(as_reactive.oracle_accepted[known], as_replay.oracle_accepted[known])


def test_the_scenario_table_counts_decisions_and_conflict_times(scene: RecordingScene,
                                                                gt_logs: list[ScenarioLog]) -> None:
    params = ClosedLoop().params
    traces = [trace_of(log, scene, params) for log in gt_logs]
    for t in traces:
        assert (t.conflict_ttc >= t.ttc).all(), "the conflict TTC looks at a subset of the nearby vehicles"
    table = scenario_table([summarise_trace(t, 0.2, 5.0, False) for t in traces])
    assert (table["unsafe_accepts"] == 0).all() and (table["lost_chances"] == 0).all()
    assert (table["gap_checks"] > 0).any()
    assert ((table["tet_s"] >= 0) & (table["tit_s2"] >= 0) & (table["tit_s2"] <= 3.0 * table["tet_s"] + 1e-9)).all()
    assert ((table["standing_s"] >= 0) & (table["aborts"] >= 0)).all()
    # the lag vehicle's critical merges: a DRAC above the threshold, however far above, counts once
    drac = table["lag_drac_max"]
    np.testing.assert_array_equal(table["lag_drac_conflict"].isna(), drac.isna())
    assert (table["lag_drac_conflict"].dropna() == (drac.dropna() > DRAC_CONFLICT)).all()
    near_miss = replace(traces[0], lag_drac_max=1844.0)
    assert scenario_table([summarise_trace(near_miss, 0.2, 5.0, False)])["lag_drac_conflict"].tolist() == [1.0]


def test_gt_displaced_as_a_forecaster_errs_keeps_its_error_per_vehicle_through_the_scenario(
        scene: RecordingScene, gt_logs: list[ScenarioLog]) -> None:
    from povl.closed_loop.matched_noise import MatchedNoiseForecaster

    profile = np.stack([np.linspace(0.1, 4.0, 25), np.linspace(0.05, 0.5, 25)], axis=1)
    noisy = MatchedNoiseForecaster(25, "CV", profile)
    scenario = gt_logs[0].scenario
    log = ClosedLoop().run_log(scene, scenario, noisy)
    offsets: dict[int, np.ndarray] = {}
    for record in log.steps:
        exact = recorded_future(scene, record.perceived.rows, 25)
        z = (record.forecast - exact) / profile[None]
        np.testing.assert_allclose(record.sigma, np.broadcast_to(profile, record.sigma.shape))
        for i, vehicle in enumerate(record.perceived.track_id.tolist()):
            np.testing.assert_allclose(z[i], np.broadcast_to(z[i, 0], z[i].shape), atol=1e-9)  # one draw per horizon
            if vehicle in offsets:
                np.testing.assert_allclose(z[i, 0], offsets[vehicle], atol=1e-9)  # and per scenario
            offsets[vehicle] = z[i, 0]
    assert len(offsets) >= 3
    draws = np.array(list(offsets.values()))
    assert np.abs(draws).max() < 5.0 and draws.std() > 0.3
    noisy.begin(replace(scenario, start_step=scenario.start_step + 1))  # another scenario draws anew
    again = noisy.forecast(scene, _perceived_at(scene, log, 0))
    assert not np.allclose(again.positions, log.steps[0].forecast)


def _perceived_at(scene: RecordingScene, log: ScenarioLog, k: int) -> Perceived:
    """The perceived vehicles of step ``k`` of ``log`` as the forecasters take them (rows only)."""
    from types import SimpleNamespace

    record = log.steps[k]
    return SimpleNamespace(vehicles=record.perceived, rows=record.perceived.rows)  # type: ignore[return-value]
