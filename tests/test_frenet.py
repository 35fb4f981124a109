"""The Frenet frame of a reference path: exact round trips and the right signs."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from povl.road import ReferencePath


def curved_path(radius: float, turn: float, n: int) -> ReferencePath:
    theta = np.linspace(0.0, turn, n)
    return ReferencePath(np.stack([radius * np.sin(theta), radius * (1.0 - np.cos(theta))], axis=1))


@settings(max_examples=40, deadline=None)
@given(
    radius=st.floats(80.0, 5000.0) | st.floats(-5000.0, -80.0),
    turn=st.floats(0.05, 1.5),
    n=st.integers(3, 400),
    seed=st.integers(0, 2**31 - 1),
)
def test_round_trip_is_exact_on_curved_paths(radius: float, turn: float, n: int, seed: int) -> None:
    path = curved_path(radius, turn, n)
    rng = np.random.default_rng(seed)
    s = rng.uniform(path.s_start, path.s_end, 500)
    d = rng.uniform(-0.2, 0.2, 500) * abs(radius)
    x, y = path.to_cartesian(s, d)
    s2, d2 = path.to_frenet(x, y)
    np.testing.assert_allclose(s2, s, atol=1e-3)
    np.testing.assert_allclose(d2, d, atol=1e-3)


def test_s_grows_along_the_path_and_d_is_positive_to_the_left() -> None:
    path = curved_path(300.0, 1.0, 200)
    s, d = path.to_frenet(*path.to_cartesian(np.linspace(1, path.length - 1, 100), 0.0))
    assert np.all(np.diff(s) > 0) and np.abs(d).max() < 1e-9
    # the path turns left (counter-clockwise), so the centre of the circle is on its left
    _, d_centre = path.to_frenet(0.0, 300.0)
    assert d_centre > 0
    straight = ReferencePath([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]], s_origin=5.0)
    s, d = straight.to_frenet([7.0, 12.0], [2.0, -3.0])
    np.testing.assert_allclose(s, [2.0, 7.0])
    np.testing.assert_allclose(d, [2.0, -3.0])


def test_the_frame_has_no_jump_at_a_joint() -> None:
    path = ReferencePath([[0.0, 0.0], [10.0, 0.0], [20.0, 5.0]])
    s = np.linspace(9.0, 11.0, 2001)
    x, y = path.to_cartesian(s, 4.0)
    steps = np.hypot(np.diff(x), np.diff(y))
    assert steps.max() < 5 * np.median(steps)
