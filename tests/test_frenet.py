"""The Frenet frame of a reference path: exact round trips, monotone s, the right sign of d."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from povl.road import ReferencePath


@st.composite
def curved_paths(draw: st.DrawFn) -> tuple[ReferencePath, float]:
    """A random smooth road: piecewise-constant curvature (|R| >= 100 m), vertices every 0.5-5 m,
    turning by at most 1.5 rad in all (a road does not loop back within reach of itself)."""
    n = draw(st.integers(3, 300))
    spacing = draw(st.floats(0.5, 5.0))
    k = min(0.01, 1.5 / (spacing * (n - 1)))
    pieces = draw(st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=6))
    pieces = [k * p for p in pieces]
    curvature = np.repeat(pieces, int(np.ceil(n / len(pieces))))[: n - 1]
    heading = draw(st.floats(-np.pi, np.pi)) + np.concatenate([[0.0], np.cumsum(curvature * spacing)])
    steps = spacing * np.stack([np.cos(heading[:-1]), np.sin(heading[:-1])], axis=1)
    points = np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])
    min_radius = 1.0 / max(float(np.abs(curvature).max()), 1e-4)
    return ReferencePath(points, s_origin=draw(st.floats(0.0, spacing * (n - 1)))), min_radius


@settings(max_examples=60, deadline=None)
@given(path_and_radius=curved_paths(), seed=st.integers(0, 2**31 - 1), many=st.booleans())
def test_round_trip_within_a_millimetre(path_and_radius: tuple[ReferencePath, float], seed: int, many: bool) -> None:
    path, min_radius = path_and_radius
    rng = np.random.default_rng(seed)
    n = 30_000 if many else 300  # both the k-d tree and the lookup-grid search
    s = rng.uniform(path.s_start, path.s_end, n)
    d = rng.uniform(-0.3, 0.3, n) * min(min_radius, 100.0)
    x, y = path.to_cartesian(s, d)
    s2, d2 = path.to_frenet(x, y)
    x2, y2 = path.to_cartesian(s2, d2)
    assert np.hypot(x2 - x, y2 - y).max() < 1e-3
    np.testing.assert_allclose(s2, s, atol=1e-3)
    np.testing.assert_allclose(d2, d, atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(path_and_radius=curved_paths(), offset=st.floats(0.1, 20.0))
def test_s_increases_along_the_path_and_d_is_positive_to_the_left(
    path_and_radius: tuple[ReferencePath, float], offset: float
) -> None:
    path, min_radius = path_and_radius
    offset = min(offset, 0.3 * min_radius)
    s = np.linspace(path.s_start, path.s_end, 200)
    heading = path.heading_at(s)
    x, y = path.to_cartesian(s, 0.0)
    # points displaced to the left of the direction of travel, built without the path's own normals
    lx, ly = x - offset * np.sin(heading), y + offset * np.cos(heading)
    s_left, d_left = path.to_frenet(lx, ly)
    s_right, d_right = path.to_frenet(x + offset * np.sin(heading), y - offset * np.cos(heading))
    assert np.all(np.diff(s_left) > 0) and np.all(np.diff(s_right) > 0)
    assert np.all(d_left > 0) and np.all(d_right < 0)
    np.testing.assert_allclose(d_left, offset, rtol=0.02)


def test_straight_path_is_the_exact_orthogonal_offset() -> None:
    straight = ReferencePath([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]], s_origin=5.0)
    s, d = straight.to_frenet([7.0, 12.0, -3.0, 25.0], [2.0, -3.0, 1.0, -1.0])
    np.testing.assert_allclose(s, [2.0, 7.0, -8.0, 20.0])  # extrapolated beyond both ends
    np.testing.assert_allclose(d, [2.0, -3.0, 1.0, -1.0])


def test_the_frame_has_no_jump_at_a_joint() -> None:
    path = ReferencePath([[0.0, 0.0], [10.0, 0.0], [20.0, 5.0]])
    s = np.linspace(9.0, 11.0, 2001)
    x, y = path.to_cartesian(s, 4.0)
    steps = np.hypot(np.diff(x), np.diff(y))
    assert steps.max() < 5 * np.median(steps)
    # and back: a straight line of points across the joint maps to continuous (s, d)
    s2, d2 = path.to_frenet(np.linspace(8.0, 12.0, 2001), np.full(2001, 3.0))
    assert np.abs(np.diff(s2)).max() < 0.01 and np.abs(np.diff(d2)).max() < 0.01
