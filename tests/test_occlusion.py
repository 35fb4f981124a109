"""Occlusion: vehicles hidden behind others are not seen."""

from __future__ import annotations

import numpy as np

from povl.closed_loop.occlusion import visible


def _cars(x: list[float], y: list[float], length: float = 4.5) -> tuple[np.ndarray, ...]:
    n = len(x)
    return (np.asarray(x, float), np.asarray(y, float), np.zeros(n), np.full(n, length), np.full(n, 1.8))


def test_a_car_behind_a_truck_in_the_same_lane_is_hidden_and_the_next_lane_is_seen() -> None:
    x, y, heading, length, width = _cars([30.0, 50.0, 50.0, -30.0], [0.0, 0.0, 3.75, 0.0])
    length[0] = 16.0  # a truck ahead (22-38 m)
    width[0] = 2.55
    seen = visible((0.0, 0.0), x, y, heading, length, width)
    np.testing.assert_array_equal(seen, [True, False, True, True])


def test_a_car_half_behind_another_is_seen_and_nothing_hides_itself() -> None:
    x, y, heading, length, width = _cars([15.0, 40.0], [0.0, 2.5])
    assert visible((0.0, 0.0), x, y, heading, length, width).all()  # part of it shows beside the first
    x, y, heading, length, width = _cars([15.0, 40.0], [0.0, 1.2])
    np.testing.assert_array_equal(visible((0.0, 0.0), x, y, heading, length, width), [True, False])
    assert visible((0.0, 0.0), *_cars([15.0], [0.0])).all()
    x, y, heading, length, width = _cars([15.0, 40.0], [0.0, 0.0])
    np.testing.assert_array_equal(visible((0.0, 0.0), x, y, heading, length, width), [True, False])
    # from beside the queue both are seen
    np.testing.assert_array_equal(visible((27.0, -10.0), x, y, heading, length, width), [True, True])
