"""The MPC with branches (a contingency plan): one plan per forecast mode sharing its first inputs,
on real IPOPT solves."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from povl.plan import Branch, MPCParams, MPCPlanner, VehicleParams
from povl.plan.safety import Others, leader_limit

P = VehicleParams()
N, DT = 25, 0.2
T = np.arange(1, N + 1) * DT
LANE = (1.75 - 1.2, 1.75 + 1.2)


def _leader(s0: float, speed: float, decel: float) -> NDArray[np.float64]:
    """``(1, 25, 2)`` a car in the EV's lane from ``s0`` at ``speed`` braking at ``decel`` to a stop."""
    stop = speed / decel if decel > 0 else np.inf
    t = np.minimum(T, stop)
    s = s0 + speed * t - 0.5 * decel * t**2
    return np.stack([s, np.full(N, 1.75)], axis=1)[None]


def _branch(positions: NDArray[np.float64], weight: float, params: MPCParams) -> Branch:
    others = Others(positions[:, 0, 0], positions[:, 0, 1], positions, np.zeros_like(positions),
                    np.zeros(positions.shape[:2]), np.array([P.length]), np.array([P.width]),
                    np.ones(positions.shape[:2], np.int64))
    lead = leader_limit(others, 0.0, P.length, LANE, params.safety, 1.0)
    return Branch(positions, 1.75, 25.0, leader_limit=lead, weight=weight)



def test_one_branch_is_the_single_plan_and_two_equal_branches_plan_it_too() -> None:
    params = MPCParams()
    x = np.array([0.0, 22.0, 1.75, 0.0, 0.0, 0.0])
    leader = _leader(45.0, 20.0, 0.0)
    single = MPCPlanner(params).plan(x, np.zeros(2), leader, [3.5], (0.0, 7.0), 1.75, 25.0,
                                     leader_limit=_branch(leader, 1.0, params).leader_limit)
    one = MPCPlanner(params).plan_branches(x, np.zeros(2), [_branch(leader, 1.0, params)], [3.5], (0.0, 7.0))
    np.testing.assert_array_equal(one.result.states, single.states)
    np.testing.assert_array_equal(one.result.control, single.control)
    twin = MPCPlanner(params, branches=2, shared_steps=3).plan_branches(
        x, np.zeros(2), [_branch(leader, 0.5, params), _branch(leader, 0.5, params)], [3.5], (0.0, 7.0))
    assert twin.result.solved and not twin.result.failsafe
    for states in twin.states:
        np.testing.assert_allclose(states, single.states, atol=2e-3)
    with pytest.raises(ValueError, match="2 branches"):
        MPCPlanner(params, branches=2).plan_branches(x, np.zeros(2), [_branch(leader, 1.0, params)], [3.5], (0.0, 7.0))


@pytest.mark.parametrize("solver", ["ipopt", "rti"])
def test_the_shared_steps_hold_for_both_modes_of_a_leader_that_may_brake(solver: str) -> None:
    """A leader 60 m ahead at 25 m/s either keeps its speed (70 %) or brakes at 6 m/s^2 (30 %). The
    contingency plan's shared first steps keep the leader gap of both modes (no slack), its "brakes"
    branch keeps it throughout, and it hedges: it accelerates less now than a plan for "keeps" alone,
    and more than one for "brakes" alone. The same holds for the real-time iteration's one QP."""
    params = MPCParams(solver=solver)
    x = np.array([0.0, 25.0, 1.75, 0.0, 0.0, 0.0])
    keeps, brakes = _leader(60.0, 25.0, 0.0), _leader(60.0, 25.0, 6.0)
    shared = 3
    planner = MPCPlanner(params, branches=2, shared_steps=shared)
    plan = planner.plan_branches(x, np.zeros(2), [_branch(keeps, 0.7, params), _branch(brakes, 0.3, params)],
                                 [3.5], (0.0, 7.0))
    assert plan.result.solved and not plan.result.failsafe
    np.testing.assert_allclose(plan.inputs[0][:shared], plan.inputs[1][:shared], atol=1e-6)
    np.testing.assert_allclose(plan.states[0][: shared + 1], plan.states[1][: shared + 1], atol=1e-6)
    for branch, states in zip((keeps, brakes), plan.states, strict=True):
        lead = _branch(branch, 1.0, params).leader_limit
        reach = states[1:, 0] + params.safety.time_headway * states[1:, 1]
        assert (reach[:shared] <= lead[:shared] + 1e-3).all(), "the shared steps keep both modes' leader gap"
    brakes_lead = _branch(brakes, 1.0, params).leader_limit
    reach = plan.states[1][1:, 0] + params.safety.time_headway * plan.states[1][1:, 1]
    assert (reach <= brakes_lead + 1e-3).all() and plan.slack_m[1][0] < 1e-3, "the brakes branch is feasible"
    alone = {name: MPCPlanner(params).plan(x, np.zeros(2), mode, [3.5], (0.0, 7.0), 1.75, 25.0,
                                          leader_limit=_branch(mode, 1.0, params).leader_limit)
             for name, mode in (("keeps", keeps), ("brakes", brakes))}
    force = plan.result.control[0]  # [N]: keeps alone about -60, brakes alone the rate bound's -2000
    assert alone["brakes"].control[0] + 300.0 < force < alone["keeps"].control[0] - 300.0
    speed = plan.states[0][shared, 1]
    assert alone["brakes"].states[shared, 1] + 0.2 < speed < alone["keeps"].states[shared, 1] - 0.2
