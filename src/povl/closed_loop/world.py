"""The world a closed-loop scenario runs in: what the other vehicles do, step by step.

The closed loop asks its world for the other vehicles at the current step (a :class:`Snapshot`),
plans, and hands the world the EV's motion over the step. Two worlds share that interface:

- :class:`ReplayWorld`: the others replay their recording and never react (the recorded future
  exists, so the ground-truth forecaster is defined);
- :class:`povl.closed_loop.sumo_world.SumoWorld`: SUMO's drivers, co-simulated through libsumo, react to
  the EV (the recorded future is not theirs any more: no ground truth).

Before the scenario's start a world runs ``history`` warm-up steps in which the replaced vehicle
still drives as it did (:meth:`World.replaced` is its kinematics), so that the EV's perception has
observed the others, and the EV itself, for as long as a prediction uses.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.scenarios import RecordingScene, Scenario
from povl.data.vehicle_states import VehicleStates
from povl.features.config import V_D, V_S

NO_ROW = -1  # a vehicle of a reactive world has no row in the recording


@dataclass(frozen=True)
class Snapshot:
    """The vehicles of a world at one step (the EV and the vehicle it replaces excluded), ``M`` of them.

    Attributes:
        states: their ids, kinematics in the recording's frame, sizes and lanelets
            (:class:`~povl.data.vehicle_states.VehicleStates`).
        s, d: ``(M,)`` main-frame position [m]; vs, vd: ``(M,)`` main-frame velocity [m/s].
        rows: ``(M,)`` row in the recording scene (:data:`NO_ROW` in a reactive world).
    """

    states: VehicleStates
    s: NDArray[np.float64]
    d: NDArray[np.float64]
    vs: NDArray[np.float64]
    vd: NDArray[np.float64]
    rows: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.states)

    def take(self, index: NDArray[np.int64]) -> Snapshot:
        """The vehicles at positions ``index`` ``(K,)``, in that order."""
        return Snapshot(self.states.take(index), self.s[index], self.d[index], self.vs[index], self.vd[index],
                        self.rows[index])

    @property
    def track_id(self) -> NDArray[np.int64]:
        """``(M,)`` ids, stable while a vehicle stays in the world."""
        return self.states.track_id

    @property
    def length(self) -> NDArray[np.float64]:
        """``(M,)`` length [m]."""
        return self.states.length

    @property
    def width(self) -> NDArray[np.float64]:
        """``(M,)`` width [m]."""
        return self.states.width

    @property
    def kinematics(self) -> NDArray[np.float64]:
        """``(M, 7)`` ``x, y`` [m], ``heading`` [rad], ``vx, vy`` [m/s], ``ax, ay`` [m/s^2], recording's frame."""
        return self.states.kinematics

    @property
    def lanelet(self) -> NDArray[np.int64]:
        """``(M,)`` lanelet id (-1: unknown)."""
        return self.states.lanelet_id

    @property
    def heading(self) -> NDArray[np.float64]:
        """``(M,)`` heading [rad] relative to the road, from the main-frame velocity (0 when slow)."""
        moving = np.hypot(self.vs, self.vd) > 0.5
        return np.where(moving, np.arctan2(self.vd, np.maximum(self.vs, 1e-3)), 0.0)

    @classmethod
    def of_rows(cls, scene: RecordingScene, rows: NDArray[np.int64]) -> Snapshot:
        """The recorded vehicles at ``rows`` of ``scene``."""
        rows = np.asarray(rows, np.int64)
        states = VehicleStates(scene.track_id[rows], scene.kinematics[rows], scene.length[rows], scene.width[rows],
                               scene.lanelet[rows])
        return cls(states, scene.s[rows], scene.d[rows], scene.vs[rows], scene.vd[rows], rows)


class World(Protocol):
    """What the others do; one :meth:`reset` per scenario, then one :meth:`advance` per step."""

    name: str
    reactive: bool
    forkable: bool  # bringing it to a warm-up start is expensive: runs fork from there (:mod:`.forked_runs`)

    def reset(self, scenario: Scenario, history: int) -> None:
        """Go to ``history`` steps before the scenario's start (the replaced vehicle drives until the start)."""
        ...

    def others(self) -> Snapshot:
        """The vehicles at the current step, the replaced vehicle (the EV from the start on) excluded."""
        ...

    def replaced(self) -> NDArray[np.float64]:
        """``(7,)`` the replaced vehicle's kinematics now (warm-up steps and the start only), as in
        :attr:`Snapshot.kinematics`."""
        ...

    def ev_start(self) -> NDArray[np.float64]:
        """The EV's planning state ``[s, u, d, v, psi, psi_dot]`` at the scenario's start."""
        ...

    def advance(self, ev_states: NDArray[np.float64] | None, signal: int = 0) -> None:
        """One control step on. ``ev_states`` ``(n, 6)``: the EV's planning states at ``n`` even points
        of the step, the last one at its end (``None`` in a warm-up step); ``signal``: its blinker
        (0 off, :data:`BLINKER_LEFT` to change lanes to the left)."""
        ...

    def close(self) -> None:
        """Release what the world holds."""
        ...

    def carried(self) -> dict[str, Any]:
        """What a run leaves in the world for the next one, beyond the simulation (plain values)."""
        ...

    def carry(self, carried: dict[str, Any]) -> None:
        """Take over what :meth:`carried` returned in a forked copy of this world."""
        ...


BLINKER_LEFT = 2  # SUMO's signal bit of the left blinker


def initial_state(scene: RecordingScene, row: int) -> NDArray[np.float64]:
    """EV state at a recorded row: position, speed along its path, heading relative to the road."""
    features = scene.features[row]
    v_s, v_d = float(features[V_S]), float(features[V_D])
    return np.array([scene.s[row], v_s, scene.d[row], 0.0, np.arctan2(v_d, max(v_s, 0.1)), 0.0])


class ReplayWorld:
    """The recording replayed: the others never react to the EV."""

    name = "replay"
    reactive = False
    forkable = False

    def __init__(self, scene: RecordingScene) -> None:
        self.scene = scene
        self._track_id = scene.track_id
        self._scenario: Scenario | None = None
        self.step = 0

    def reset(self, scenario: Scenario, history: int) -> None:
        self._scenario = scenario
        self.step = scenario.start_step - history

    def others(self) -> Snapshot:
        rows = self.scene.rows_at(self.step)
        return Snapshot.of_rows(self.scene, rows[self._track_id[rows] != self._current().track_id])

    def replaced(self) -> NDArray[np.float64]:
        scenario = self._current()
        return self.scene.kinematics[scenario.start_row - (scenario.start_step - self.step)]

    def ev_start(self) -> NDArray[np.float64]:
        return initial_state(self.scene, self._current().start_row)

    def advance(self, ev_states: NDArray[np.float64] | None, signal: int = 0) -> None:
        self.step += 1

    def close(self) -> None:
        pass

    def carried(self) -> dict[str, Any]:
        return {}

    def carry(self, carried: dict[str, Any]) -> None:
        pass

    def _current(self) -> Scenario:
        if self._scenario is None:
            raise RuntimeError("reset() the world before stepping it")
        return self._scenario
