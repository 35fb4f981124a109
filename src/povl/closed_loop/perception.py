"""What the EV perceives: the vehicles within range, and itself, in an online scene.

Every step the vehicles of the world (:mod:`povl.closed_loop.world`) within ``perception_range`` (centre
distance) of the EV and the EV itself go into one :class:`~povl.online.OnlineScene` as a frame, exactly as a perception
stack would hand them over; the features of every perceived vehicle are then computed from that
scene, so their surrounding vehicles include the EV (and not the recorded vehicle it replaced). A
vehicle's observation starts when it comes into range (after a gap in range it starts again).
The EV takes the replaced vehicle's track id, so the replaced vehicle's recorded steps before the
scenario's start are the EV's own history.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.occlusion import visible
from povl.closed_loop.scenarios import RecordingScene
from povl.closed_loop.world import Snapshot
from povl.data.vehicle_states import VehicleStates
from povl.features.config import FeatureConfig
from povl.features.samples import Batch
from povl.online import Frame, Observations, OnlineScene


@dataclass
class Perceived:
    """The other vehicles the EV perceives at one step, nearest first.

    Attributes:
        vehicles: the ``M`` perceived vehicles, as the world has them at this step.
        observations: the online scene's output at this step (the EV included).
        index: ``(M,)`` each one's position in ``observations``.
    """

    vehicles: Snapshot
    observations: Observations
    index: NDArray[np.int64]

    @property
    def rows(self) -> NDArray[np.int64]:
        """``(M,)`` their rows in the recording scene (``NO_ROW`` in a reactive world)."""
        return self.vehicles.rows

    @property
    def lengths(self) -> NDArray[np.int64]:
        """``(M,)`` steps each has been observed (1..T_max)."""
        t_max = self.observations.history.shape[1]
        return np.minimum(self.observations.observed[self.index], t_max)

    def batch(self, pick: NDArray[np.bool_], horizon: int) -> Batch:
        """The observations of the perceived vehicles ``pick`` ``(M,)`` as a batch."""
        return self.observations.batch_of(self.index[pick], horizon)


@dataclass(frozen=True)
class EgoKinematics:
    """The EV as the perception sees it, in the recording's frame: centre ``x, y`` [m], ``heading``
    [rad], velocity ``vx, vy`` [m/s], acceleration ``ax, ay`` [m/s^2]."""

    x: float
    y: float
    heading: float
    vx: float
    vy: float
    ax: float
    ay: float


def ego_kinematics(scene: RecordingScene, state: NDArray[np.float64], previous: EgoKinematics | None
                   ) -> EgoKinematics:
    """The EV's Cartesian kinematics from its planning-frame state ``[s, u, d, v, psi, psi_dot]``; the
    acceleration is the velocity's change since ``previous`` (zero without one)."""
    path = scene.road.main_path
    s, d = np.array([state[0]]), np.array([state[2]])
    x, y = path.to_cartesian(s, d)
    heading = float(path.heading_at(s)[0]) + float(state[4])
    u, v = float(state[1]), float(state[3])
    vx = u * np.cos(heading) - v * np.sin(heading)
    vy = u * np.sin(heading) + v * np.cos(heading)
    ax = (vx - previous.vx) / scene.dt if previous is not None else 0.0
    ay = (vy - previous.vy) / scene.dt if previous is not None else 0.0
    return EgoKinematics(float(x[0]), float(y[0]), heading, float(vx), float(vy), float(ax), float(ay))


def recorded_ego(scene: RecordingScene, row: int) -> EgoKinematics:
    """The replaced vehicle's recorded kinematics at ``row`` (the EV's history before the start)."""
    return kinematics_of(scene.kinematics[row])


def kinematics_of(values: NDArray[np.float64]) -> EgoKinematics:
    """:class:`EgoKinematics` of one ``(7,)`` row ``x, y, heading, vx, vy, ax, ay``."""
    return EgoKinematics(*(float(v) for v in values))


class Perception:
    """The EV's online scene; one :meth:`observe` per step, steps consecutive.

    Args:
        scene: the recording scene (its roads; the carriageway the EV drives on).
        config: the feature settings of the forecasters.
        ego_track: the replaced vehicle's track id, which the EV takes.
        ego_size: the EV's ``(length, width)`` [m].
        perception_range: centre distance [m] within which the EV perceives a vehicle.
        occlusion: a vehicle hidden behind others (:mod:`povl.closed_loop.occlusion`) is not perceived either.
    """

    def __init__(self, scene: RecordingScene, config: FeatureConfig, ego_track: int, ego_size: tuple[float, float],
                 perception_range: float, occlusion: bool = False) -> None:
        self.occlusion = occlusion
        self.config = config
        self.online = OnlineScene(scene.roads, config, config.sample_rate_hz)
        self.ego_track = ego_track
        self.ego_size = ego_size
        self.perception_range = perception_range
        self._road_key = scene.road_key

    def observe(self, step: int, others: Snapshot, ego: EgoKinematics) -> Perceived:
        """Perceive ``others`` (the world's vehicles at ``step``, the EV excluded) from the EV at ``ego``."""
        others = others.take(np.flatnonzero(others.track_id != self.ego_track))
        k = others.kinematics
        dist = np.hypot(k[:, 0] - ego.x, k[:, 1] - ego.y)
        inside = np.flatnonzero(dist <= self.perception_range)
        near = others.take(inside[np.argsort(dist[inside], kind="stable")])
        if self.occlusion:
            k = near.kinematics
            near = near.take(np.flatnonzero(visible((ego.x, ego.y), k[:, 0], k[:, 1], k[:, 2], near.length,
                                                    near.width)))
        ego_row = VehicleStates(np.array([self.ego_track], np.int64),
                                np.array([[ego.x, ego.y, ego.heading, ego.vx, ego.vy, ego.ax, ego.ay]]),
                                np.array([self.ego_size[0]]), np.array([self.ego_size[1]]), np.array([-1], np.int64))
        frame = Frame.of_states(step, VehicleStates.concat([near.states, ego_row]),
                                direction=np.full(len(near) + 1, self._road_key, np.int64))
        observations = self.online.update(frame)
        assert observations is not None  # the scene runs at the sample rate: every step is a sample step
        order = np.argsort(observations.track_id, kind="stable")
        found = np.searchsorted(observations.track_id[order], near.track_id)
        found = np.minimum(found, max(len(order) - 1, 0))
        placed = observations.track_id[order][found] == near.track_id if len(order) else np.zeros(0, bool)
        # a vehicle the scene could not place on a modelled road is not perceived
        return Perceived(near.take(np.flatnonzero(placed)), observations, order[found[placed]])
