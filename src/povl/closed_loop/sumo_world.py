"""The reactive world: SUMO's drivers, co-simulated through libsumo, with the EV among them.

The recording's own simulation is run again (the generator's network, routes, seed and options:
:func:`povl.sim.generate.site_files`, :func:`povl.sim.fcd.simulation_options`), which reproduces
the recording to within its smoothing (about 2 cm), up to each scenario's warm-up start, once per
scenario: every forecaster's run is forked from that state (:mod:`povl.closed_loop.forked_runs`),
so that every forecaster meets the recording's traffic, and the next scenario goes straight on
from it. (SUMO's ``saveState`` / ``loadState`` would do that without a fork, but a loaded state
does not continue as the simulation did, nor twice alike: the vehicle counts differed between
loads of one state, random-number generators saved with it.) The merging vehicle drives itself through
the warm-up; from the start it is the EV: its speed and lane-change modes are off, it is moved
with ``moveToXY`` to the planner's state at each of SUMO's 0.04-s steps, its size is the EV's, and
its left blinker is on while it changes lanes, so that SUMO's cooperative lane changing sees it.
The others are SUMO's drivers and react to it (brake, open gaps, change lanes); their recorded
futures are not theirs any more, so the ground-truth forecasters do not exist here.

The others are handed over as the recording has them: main-frame ``(s, d)`` from SUMO's lane,
position and lateral position on the generator's road geometry, moved back from SUMO's front
bumper to the centre along SUMO's angle (the recording's reference point, as the generator
writes it; the EV's front is placed half its length ahead of the planner's centre), velocity and
acceleration from SUMO's speed, angle and acceleration, lanelets from the site's map, only inside
the recorded view. A vehicle keeps its recorded track id (matched at the warm-up start); one that
enters later gets a new id above the recording's.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.scenarios import RecordingScene, Scenario
from povl.closed_loop.world import NO_ROW, Snapshot
from povl.data.vehicle_states import VehicleStates
from povl.errors import PovlInputError, SimulationError
from povl.sim.benchmark import GENERATOR_VERSION, MANIFEST
from povl.sim.fcd import simulation_options
from povl.sim.generate import STUCK_REMOVAL_S, RecordingSpec, site_files, site_map_of
from povl.sim.lanelet_location import locate_lanelets
from povl.sim.sites import ALL_SITES, AnySite
from povl.sim.sumo_tools import sumo_binary
from povl.sim.traffic import FRAME_RATE, STEP_LENGTH_S, WARMUP_S, TrafficSpec, vehicle_classes

# [m] a SUMO vehicle within this of a recorded one at the warm-up start is that vehicle: the recording's
# lateral smoothing over 10 m of travel moves a slow vehicle that changes lanes by up to about 1.1 m
MATCH_M = 2.5
KEEP_ROUTE = 2  # moveToXY may place the EV on any lane (its route follows where it is put)


def recording_spec(record: dict[str, Any]) -> RecordingSpec:
    """The generator's spec of a prepared recording (``record``: its entry in the prepared manifest),
    read from the benchmark manifest beside its tracks file.

    Raises:
        PovlInputError: the recording was not written by this generator, or its site is a drawn one
            (the wide benchmark), which the co-simulation does not rebuild. Driver mixes (drawn
            profiles, the calibrated population) are rebuilt.
    """
    tracks = Path(record["tracks_file"])
    path = tracks.parent.parent / MANIFEST
    try:
        config = json.loads(path.read_text(encoding="utf-8"))["config"]
    except (OSError, ValueError, KeyError, TypeError):
        raise PovlInputError(f"{tracks}: the SUMO world needs the recording's simulation, and {path} is not a "
                             "benchmark manifest (real recordings can only be replayed)") from None
    if config.get("generator_version") != GENERATOR_VERSION:
        raise PovlInputError(f"{path}: written by generator version {config.get('generator_version')}, "
                             f"this one is {GENERATOR_VERSION}: regenerate the benchmark")
    wanted = int(record["recording_id"])
    entry = next((r for r in config.get("recordings", []) if r.get("recording_id") == wanted), None)
    if entry is None:
        raise PovlInputError(f"{path}: no recording {wanted}")
    site = ALL_SITES.get(entry["site"])
    if site is None or config.get("sites", {}).get(entry["site"]) != json.loads(json.dumps(site.to_json())):
        raise PovlInputError(f"{path}: recording {wanted}'s site {entry['site']!r} is not one of the generator's "
                             "named sites (the SUMO world rebuilds those only)")
    try:
        traffic = TrafficSpec.from_json(entry["traffic"])
    except (TypeError, ValueError, KeyError) as error:
        raise PovlInputError(f"{path}: recording {wanted}'s traffic is not the generator's ({error})") from None
    return RecordingSpec(wanted, entry["site"], traffic, float(entry["duration_s"]), int(entry["seed"]),
                         entry.get("split", "train"), resolve_stuck=bool(entry.get("resolve_stuck", False)))


class SumoWorld:
    """One recording's SUMO simulation as a closed-loop world (one per process: libsumo is a singleton).

    Args:
        scene: the recording's scene (its step, the recorded vehicles to match at a warm-up start).
        spec: the generator's spec of the recording (:func:`recording_spec`).
        ev_size: the EV's ``(length, width)`` [m], given to the replaced vehicle from the start.
    """

    name = "sumo"
    reactive = True
    forkable = True

    @classmethod
    def of_record(cls, scene: RecordingScene, record: dict[str, Any], ev_size: tuple[float, float]) -> SumoWorld:
        """The world of a prepared recording (``record``: its prepared-manifest entry)."""
        return cls(scene, recording_spec(record), ev_size)

    def __init__(self, scene: RecordingScene, spec: RecordingSpec, ev_size: tuple[float, float]) -> None:
        import libsumo

        self._sumo = libsumo
        self.scene = scene
        self.ev_size = ev_size
        site: AnySite = spec.resolve_site()
        self._site = site
        self._main = site.main_path()  # the generator's main frame (SUMO lanes are mapped onto it)
        self._road = scene.road.main_path  # the planning frame: the recording's road model's
        self._work = tempfile.TemporaryDirectory(prefix="povl_world_")
        work = Path(self._work.name)
        network, routes = site_files(site, spec.traffic, spec.duration_s, work)
        self._network = network
        self._site_map = site_map_of(site, network)
        self._options = [
            sumo_binary("sumo"),
            *simulation_options(network.net_file, routes, spec.seed, site.lane_width,
                                ballistic=spec.traffic.drivers is not None,
                                remove_stuck_s=STUCK_REMOVAL_S if spec.resolve_stuck else None),
        ]
        self._frames_per_step = round(FRAME_RATE * scene.dt)
        self._classes = vehicle_classes()
        self._clean = False  # the running simulation is the recording's (nothing moved by the EV yet)
        self._started = False
        self._ids: dict[str, int] = {}
        self._next_id = int(scene.track_id.max(initial=-1)) + 1
        self._ev = ""
        self._driving = False
        self.step = 0

    # -- time -------------------------------------------------------------------------------------
    def sumo_time(self, step: int) -> float:
        """SUMO's time [s] whose state is the recording's at the 5-Hz ``step`` (frame 0 is the end of
        warm-up; the state after the step that ends at ``t`` is FCD's frame of ``t`` minus one step)."""
        return WARMUP_S + (step * self._frames_per_step + 1) * STEP_LENGTH_S

    def _start(self) -> None:
        sumo = self._sumo
        if self._started:
            sumo.load(self._options[1:])
        else:
            sumo.start(self._options)
            self._started = True
        self._clean = True

    def _go_to(self, step: int) -> None:
        """SUMO at the recording's state of ``step``: straight on where the running simulation is still
        the recording's and not past it, else simulated again from the beginning."""
        sumo = self._sumo
        target = self.sumo_time(step)
        if not (self._started and self._clean and sumo.simulation.getTime() <= target + 1e-9):
            self._start()
        sumo.simulationStep(target)

    # -- the world interface ------------------------------------------------------------------------
    def reset(self, scenario: Scenario, history: int) -> None:
        self.step = scenario.start_step - history
        self._go_to(self.step)
        self._ids = {}
        self._driving = False
        recorded = Snapshot.of_rows(self.scene, self.scene.rows_at(self.step))
        vehicles, x, y, _ = self._positions()
        if len(vehicles) and len(recorded):
            k = recorded.kinematics
            dist = np.hypot(x[:, None] - k[None, :, 0], y[:, None] - k[None, :, 1])
            nearest = np.argmin(dist, axis=1)
            for i in np.flatnonzero(dist[np.arange(len(vehicles)), nearest] <= MATCH_M):
                self._ids[vehicles[i]] = int(recorded.track_id[nearest[i]])
        ev = [v for v, t in self._ids.items() if t == scenario.track_id]
        if not ev:
            raise SimulationError(f"recording {scenario.recording_id}: the re-simulation has no vehicle at track "
                                  f"{scenario.track_id}'s recorded position at step {self.step} (a changed SUMO or "
                                  "generator does not reproduce the recording)")
        self._ev = ev[0]

    def others(self) -> Snapshot:
        vehicles, x, y, heading = self._positions()
        s_site, _ = self._main.to_frenet(x, y)
        keep = np.flatnonzero((np.asarray(vehicles) != self._ev) & (s_site >= self._site.view[0])
                              & (s_site <= self._site.view[1])) if vehicles else np.zeros(0, np.int64)
        return self._snapshot([vehicles[i] for i in keep], x[keep], y[keep], heading[keep])

    def replaced(self) -> NDArray[np.float64]:
        _, x, y, heading = self._positions([self._ev])
        return self._snapshot([self._ev], x, y, heading).kinematics[0]

    def ev_start(self) -> NDArray[np.float64]:
        _, x, y, heading = self._positions([self._ev])
        s, d = self._road.to_frenet(x, y)
        psi = float(np.angle(np.exp(1j * (heading[0] - float(self._road.heading_at(s)[0])))))
        return np.array([s[0], self._sumo.vehicle.getSpeed(self._ev), d[0], 0.0, psi, 0.0])

    def advance(self, ev_states: NDArray[np.float64] | None, signal: int = 0) -> None:
        sumo = self._sumo
        if ev_states is None:
            sumo.simulationStep(self.sumo_time(self.step + 1))
        else:
            if len(ev_states) != self._frames_per_step:
                raise ValueError(f"the SUMO world takes {self._frames_per_step} EV states per step")
            if not self._driving:
                self._take_over()
            sumo.vehicle.setSignals(self._ev, signal)
            for state in ev_states:
                self._move_ev(state)
                sumo.simulationStep()
        if ev_states is not None:
            self._clean = False  # the EV has moved: no longer the recording's simulation
        self.step += 1

    def ev_position(self) -> NDArray[np.float64]:
        """``(2,)`` the EV's planning-frame ``(s, d)`` [m] in SUMO now."""
        _, x, y, _ = self._positions([self._ev])
        s, d = self._road.to_frenet(x, y)
        return np.array([s[0], d[0]])

    def speed_of(self, track_id: int) -> float:
        """SUMO's speed [m/s] of the vehicle with ``track_id`` now (NaN: not in the simulation)."""
        present = set(self._sumo.vehicle.getIDList())
        for vehicle, tid in self._ids.items():
            if tid == track_id and vehicle in present:
                return float(self._sumo.vehicle.getSpeed(vehicle))
        return float("nan")

    def close(self) -> None:
        if self._started:
            self._sumo.close()
            self._started = False
        self._work.cleanup()

    def carried(self) -> dict[str, Any]:
        return {"next_id": self._next_id}  # new vehicles' ids keep counting up from run to run

    def carry(self, carried: dict[str, Any]) -> None:
        self._next_id = int(carried["next_id"])

    # -- SUMO <-> the recording's frame ---------------------------------------------------------------
    def _take_over(self) -> None:
        """The replaced vehicle becomes the EV: SUMO no longer drives it, and it has the EV's size."""
        v = self._sumo.vehicle
        v.setSpeedMode(self._ev, 0)
        v.setLaneChangeMode(self._ev, 0)
        v.setLength(self._ev, self.ev_size[0])
        v.setWidth(self._ev, self.ev_size[1])
        self._driving = True

    def _move_ev(self, state: NDArray[np.float64]) -> None:
        """Place the EV at planning state ``state`` for SUMO's next step."""
        s, d = np.array([state[0]]), np.array([state[2]])
        x, y = self._road.to_cartesian(s, d)
        heading = float(self._road.heading_at(s)[0]) + float(state[4])
        ahead = 0.5 * self.ev_size[0]  # SUMO places the front bumper
        x_front, y_front = float(x[0]) + ahead * np.cos(heading), float(y[0]) + ahead * np.sin(heading)
        try:
            self._sumo.vehicle.moveToXY(self._ev, "", -1, x_front, y_front, 90.0 - np.rad2deg(heading), KEEP_ROUTE)
        except self._sumo.TraCIException as error:
            raise SimulationError(f"SUMO cannot place the EV at s = {state[0]:.1f} m, d = {state[2]:.1f} m: "
                                  f"{error}") from None
        self._sumo.vehicle.setPreviousSpeed(self._ev, max(float(state[1]), 0.0))

    def _positions(self, vehicles: list[str] | None = None) -> tuple[list[str], NDArray[np.float64],
                                                                      NDArray[np.float64], NDArray[np.float64]]:
        """SUMO's vehicles (all, or ``vehicles``), their centres ``x, y`` [m] in the recording's frame
        and headings [rad]: the front from the lane position on the generator's road geometry (as the
        generator maps it), moved back by half the vehicle's length along SUMO's angle."""
        v = self._sumo.vehicle
        names = list(v.getIDList()) if vehicles is None else vehicles
        s, d = np.empty(len(names)), np.empty(len(names))
        off_lane = np.zeros(len(names), bool)
        for i, name in enumerate(names):
            lane = self._network.lanes.get(v.getLaneID(name))
            if lane is None:  # between lanes, where moveToXY put the EV off the road: SUMO's own position
                off_lane[i] = True
                continue
            a, b = lane.frenet(np.array([v.getLanePosition(name)]), np.array([v.getLateralLanePosition(name)]))
            s[i], d[i] = a[0], b[0]
        x, y = self._main.to_cartesian(s, d)
        for i in np.flatnonzero(off_lane):
            x[i], y[i] = v.getPosition(names[i])
        heading = np.deg2rad(90.0 - np.array([v.getAngle(name) for name in names]))
        half = 0.5 * np.array([v.getLength(name) for name in names])
        return names, x - half * np.cos(heading), y - half * np.sin(heading), heading

    def _snapshot(self, vehicles: list[str], x: NDArray[np.float64], y: NDArray[np.float64],
                  heading: NDArray[np.float64]) -> Snapshot:
        v = self._sumo.vehicle
        n = len(vehicles)
        s_site, d_site = self._main.to_frenet(x, y)
        s, d = self._road.to_frenet(x, y)
        speed = np.array([v.getSpeed(name) for name in vehicles])
        accel = np.array([v.getAcceleration(name) for name in vehicles])
        size = np.array([self._classes[v.getTypeID(name)][1:] for name in vehicles]).reshape(n, 2)
        if self._ev in vehicles and self._driving:
            size[vehicles.index(self._ev)] = self.ev_size
        vx, vy = speed * np.cos(heading), speed * np.sin(heading)
        road = self._road.heading_at(s)
        vs = vx * np.cos(road) + vy * np.sin(road)
        vd = -vx * np.sin(road) + vy * np.cos(road)
        kinematics = np.stack([x, y, heading, vx, vy, accel * np.cos(heading), accel * np.sin(heading)], axis=1)
        lanelet = locate_lanelets(x, y, s_site, d_site, size[:, 1], self._site_map).lanelet_id.astype(np.int64) \
            if n else np.zeros(0, np.int64)
        states = VehicleStates(np.array([self._track_of(name) for name in vehicles], np.int64),
                               kinematics.reshape(n, 7), size[:, 0].astype(np.float64),
                               size[:, 1].astype(np.float64), lanelet)
        return Snapshot(states, s, d, vs, vd, np.full(n, NO_ROW, np.int64))

    def _track_of(self, vehicle: str) -> int:
        if vehicle not in self._ids:
            self._ids[vehicle] = self._next_id
            self._next_id += 1
        return self._ids[vehicle]
