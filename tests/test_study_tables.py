"""The study's comparisons: paired bootstrap differences and the at-fault rate's interval."""

from __future__ import annotations

import numpy as np
import pandas as pd

from povl.study.comparisons import paired, wilson_interval


def test_wilson_interval_matches_known_values_and_stays_open_at_zero_events() -> None:
    lo, hi = wilson_interval(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    lo, hi = wilson_interval(0, 245)
    assert lo == 0.0 and 0.01 < hi < 0.02


def test_paired_difference_is_per_scenario_and_its_interval_holds_the_mean() -> None:
    rng = np.random.default_rng(0)
    n = 200
    base = rng.normal(2.0, 1.0, n)
    rows = []
    for name, shift in (("CV", 0.0), ("POVL", 0.3)):  # POVL keeps 0.3 s more TTC in every scenario
        rows += [{"forecaster": name, "recording_id": 1, "road": 0, "track_id": i, "start_step": 0,
                  "min_ttc_s": base[i] + shift} for i in range(n)]
    result = paired(pd.DataFrame(rows), "min_ttc_s", "CV", "POVL")
    assert result["scenarios"] == n
    assert abs(result["mean"] + 0.3) < 1e-9
    np.testing.assert_allclose(result["ci95"], [-0.3, -0.3], atol=1e-9)  # a constant difference has no spread


def test_the_bootstrap_interval_has_the_width_of_the_mean_s_spread() -> None:
    rng = np.random.default_rng(1)
    n = 400
    noise = rng.normal(0.0, 1.0, n)
    rows = [{"forecaster": "CV", "recording_id": 1, "road": 0, "track_id": i, "start_step": 0, "mean_jerk": 0.0}
            for i in range(n)]
    rows += [{"forecaster": "POVL", "recording_id": 1, "road": 0, "track_id": i, "start_step": 0,
              "mean_jerk": float(noise[i])} for i in range(n)]
    result = paired(pd.DataFrame(rows), "mean_jerk", "CV", "POVL")
    lo, hi = result["ci95"]
    assert lo < result["mean"] < hi
    expected = 2 * 1.96 * noise.std() / np.sqrt(n)
    assert 0.8 * expected < hi - lo < 1.2 * expected


def test_the_interval_resamples_vehicles_not_their_start_offsets() -> None:
    """Three start offsets of one vehicle that agree are one observation, not three: the interval is
    as wide as for one scenario per vehicle."""
    rng = np.random.default_rng(2)
    n = 300
    noise = rng.normal(0.0, 1.0, n)
    rows = []
    for offset in (0, 10, 20):
        rows += [{"forecaster": "CV", "recording_id": 1, "road": 0, "track_id": i, "start_step": offset,
                  "tet_s": 0.0} for i in range(n)]
        rows += [{"forecaster": "POVL", "recording_id": 1, "road": 0, "track_id": i, "start_step": offset,
                  "tet_s": float(noise[i])} for i in range(n)]
    result = paired(pd.DataFrame(rows), "tet_s", "CV", "POVL")
    assert result["scenarios"] == 3 * n and result["vehicles"] == n
    lo, hi = result["ci95"]
    expected = 2 * 1.96 * noise.std() / np.sqrt(n)
    assert 0.8 * expected < hi - lo < 1.2 * expected
