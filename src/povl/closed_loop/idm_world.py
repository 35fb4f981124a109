"""A reactive world for any recording: its vehicles follow their recorded paths and brake for the EV.

The only reactive world a user's own highD or exiD recording can have (the SUMO world rebuilds only
recordings this project generated). Like nuPlan's "smart agents", every other vehicle keeps to the
path it was recorded on (its lateral position and heading are its recording's at the same ``s``:
it changes lanes where it did) and reacts longitudinally with the Intelligent Driver Model (IDM,
Treiber, Hennecke and Helbing 2000) to what is in its way. What makes this world differ from a
plain IDM simulation is that it replays the recording wherever nothing differs from it:

* a vehicle reacts to what differs from its recording: at each sub-step the IDM's acceleration in
  the situation now (the nearest vehicle ahead on its path, the EV included, its footprint
  overlapping laterally with ``lateral_margin`` added) is compared with the IDM's acceleration in
  the situation the recording had at that time (its recorded leader, the replaced vehicle
  included); the vehicle adds the shortfall, if any, to its recorded acceleration. Short recorded
  headways thus cause no reaction, only a situation worse than the recorded one does;
* a vehicle is **attached** to its recording while it does not react: it is exactly where the
  recording has it, so that with an EV that keeps to the replaced vehicle's recording this world
  is the replay. One that reacts **detaches**: from then on it moves at its recorded acceleration
  plus the reaction plus a pull back towards its recorded position and speed (at most
  ``max_accel``), and re-attaches when it is back within ``attach_m`` and ``attach_mps`` with no
  reaction; past the end of its recording it follows the plain IDM;
* the IDM's desired speed is the vehicle's recorded speed at that time (at least 1 m/s).

A vehicle enters when its recording does, where its recording has it; a detached one leaves at the
end of its recorded path (one that has not got there by the recording's end stays, at its last
recorded lateral position). The EV's footprint is the planner's; its blinker is not seen (no
courtesy yielding: a vehicle reacts to the EV only once the EV is in its way). Integrated at the
EV's sub-steps (the points :meth:`advance` is given), semi-implicitly.

All in the main carriageway's Frenet frame (``s`` along, ``d`` to the left [m]) and at the
recording's 5-Hz steps, with the recording's frame for the kinematics the perception reads.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from povl.closed_loop.scenarios import RecordingScene, Scenario
from povl.closed_loop.world import NO_ROW, ReplayWorld, Snapshot
from povl.data.vehicle_states import VehicleStates

IDM_WORLD_VERSION = 3  # raised when the world's behaviour changes, so that stored results are redone
REACTION_MPS2 = 1e-3  # [m/s^2] a reaction weaker than this leaves a vehicle attached to its recording


@dataclass(frozen=True)
class IdmParams:
    """The IDM and the attachment to the recording.

    Attributes:
        max_accel: IDM ``a`` [m/s^2]; also the most the catch-up towards the recording adds.
        comfort_decel: IDM ``b`` [m/s^2]; max_decel: the hardest braking [m/s^2].
        time_gap: IDM ``T`` [s]; standstill_gap: IDM ``s_0`` [m]; delta: the free-road exponent.
        track_s, track_v: gains [1/s^2], [1/s] pulling a detached vehicle back to its recording.
        attach_m, attach_mps: back within these [m], [m/s] of its recording, a vehicle re-attaches.
        lateral_margin: [m] added to the half widths when footprints overlap laterally.
    """

    max_accel: float = 1.5
    comfort_decel: float = 2.0
    max_decel: float = 9.0
    time_gap: float = 1.2
    standstill_gap: float = 2.0
    delta: float = 4.0
    track_s: float = 0.5
    track_v: float = 1.0
    attach_m: float = 0.2
    attach_mps: float = 0.2
    lateral_margin: float = 0.2


@dataclass(frozen=True)
class TrackTable:
    """The recording's tracks as dense ``(T, U)`` arrays over its ``T`` steps and ``U`` tracks (NaN, -1:
    the track has no row at that step).

    Attributes:
        track_id: ``(U,)``; row: ``(T, U)`` the scene row; s, d, speed: ``(T, U)`` main-frame position [m]
        and speed along the road [m/s]; accel: ``(T, U)`` its rate of change [m/s^2]; first_step: the
        recording's step of index 0.
    """

    track_id: NDArray[np.int64]
    row: NDArray[np.int64]
    s: NDArray[np.float64]
    d: NDArray[np.float64]
    speed: NDArray[np.float64]
    accel: NDArray[np.float64]
    first_step: int

    @classmethod
    def of_scene(cls, scene: RecordingScene) -> TrackTable:
        """The tracks of ``scene``."""
        ids, column = np.unique(scene.track_id, return_inverse=True)
        n_steps = scene.last_step - scene.first_step + 1
        t = scene.step - scene.first_step
        row = np.full((n_steps, len(ids)), NO_ROW, np.int64)
        row[t, column] = np.arange(len(scene.track_id))
        present = row >= 0
        s = np.where(present, scene.s[row], np.nan)
        speed = np.where(present, scene.vs[row], np.nan)
        accel = np.zeros_like(speed)
        accel[1:-1] = (speed[2:] - speed[:-2]) / (2.0 * scene.dt)
        return cls(ids, row, s, np.where(present, scene.d[row], np.nan), speed, np.nan_to_num(accel), scene.first_step)


class IdmWorld(ReplayWorld):
    """The recording's vehicles on their recorded paths, braking with the IDM for the EV (module docstring).

    Until the scenario's start it is the replay (warm-up, the replaced vehicle, the EV's start state);
    from then on its own vehicles move."""

    name = "idm"
    reactive = True
    forkable = False

    def __init__(self, scene: RecordingScene, ev_size: tuple[float, float], params: IdmParams | None = None,
                 table: TrackTable | None = None) -> None:
        super().__init__(scene)
        self.params = params or IdmParams()
        self.table = table or TrackTable.of_scene(scene)
        self.ev_length, self.ev_width = ev_size
        u = len(self.table.track_id)
        first_row = np.where(self.table.row >= 0, self.table.row, np.iinfo(np.int64).max).min(axis=0)
        size_row = np.where(first_row == np.iinfo(np.int64).max, 0, first_row)
        self.length, self.width = scene.length[size_row], scene.width[size_row]
        finite = np.isfinite(self.table.s)
        self.path_end = np.where(finite.any(axis=0), np.nanmax(np.where(finite, self.table.s, -np.inf), axis=0), 0.0)
        self._live = False
        self.s, self.v, self.a = np.zeros(u), np.zeros(u), np.zeros(u)
        self.active, self.attached, self.left = (np.zeros(u, bool) for _ in range(3))
        self._replaced = -1
        self._ev: NDArray[np.float64] | None = None

    def reset(self, scenario: Scenario, history: int) -> None:
        super().reset(scenario, history)
        self._live = False
        self._ev = None
        self._replaced = int(np.searchsorted(self.table.track_id, scenario.track_id))

    def others(self) -> Snapshot:
        seen = self._snapshot() if self._live else super().others()
        # a reactive world: no vehicle's recorded future is its future (no ground truth)
        return replace(seen, rows=np.full(len(seen), NO_ROW, np.int64))

    def advance(self, ev_states: NDArray[np.float64] | None, signal: int = 0) -> None:
        if ev_states is None:
            self.step += 1
            return
        if not self._live:
            self._live = True
            self._ev = self.ev_start()
            self.active[:] = self.attached[:] = self.left[:] = False
            self._enter(self._index(self.step))
        n = len(ev_states)
        for j, ev in enumerate(ev_states):
            self._substep(ev, self.scene.dt / n, self._index(self.step) + (j + 1) / n)
        self.step += 1
        self._enter(self._index(self.step))

    def _index(self, step: int) -> int:
        return step - self.table.first_step

    def _recorded(self, t: float) -> tuple[NDArray[np.float64], ...]:
        """``(U,)`` recorded position ``s``, ``d`` [m], speed [m/s] and acceleration [m/s^2] at fractional
        step index ``t``, linear between the steps (NaN where the track has no row there)."""
        tab, last = self.table, len(self.table.s) - 1
        lo = min(int(np.floor(t + 1e-9)), last)  # a sub-step's time lands a rounding error below its step
        hi, w = min(lo + 1, last), max(t - lo, 0.0)

        def at(values: NDArray[np.float64]) -> NDArray[np.float64]:
            a, b = values[lo], values[hi]
            return np.where(np.isfinite(b), (1.0 - w) * a + w * b, a) if w > 0 else a

        return at(tab.s), at(tab.d), at(tab.speed), tab.accel[lo]

    def _recorded_heading(self, t: float) -> float:
        """[rad] the replaced vehicle's recorded heading relative to the road at fractional step index ``t``
        (from its main-frame velocity; 0 where it has no row)."""
        row = int(self.table.row[min(int(np.floor(t + 1e-9)), len(self.table.row) - 1), self._replaced])
        if row < 0:
            return 0.0
        return float(np.arctan2(self.scene.vd[row], max(float(self.scene.vs[row]), 0.1)))

    def _enter(self, t: int) -> None:
        """Tracks whose recording holds a row at step index ``t`` and that are not active yet enter, attached."""
        if t >= len(self.table.row):
            return
        new = (self.table.row[t] >= 0) & ~self.active & ~self.left
        new[self._replaced] = False
        self.active |= new
        self.attached |= new
        self.s[new], self.v[new] = self.table.s[t, new], self.table.speed[t, new]
        # an attached vehicle whose recording ends leaves with it
        gone = self.active & self.attached & (self.table.row[t] < 0)
        self.active &= ~gone
        self.left |= gone

    def _lateral(self, d_recorded: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(U,)`` every active vehicle's lateral position [m]: ``d_recorded`` ``(U,)`` for the attached, on its
        path at its ``s`` for the others."""
        d = np.where(self.attached, d_recorded, 0.0)
        detached = np.flatnonzero(self.active & ~self.attached)
        if len(detached):
            d[detached] = self._on_path(detached)[4]
        return d

    def _substep(self, ev: NDArray[np.float64], h: float, t: float) -> None:
        """Move the active vehicles over ``h`` [s] to fractional step index ``t``; ``ev`` ``(6,)``: the EV's
        planning state at ``t``."""
        p = self.params
        live = np.flatnonzero(self.active)
        if self._ev is None:
            self._ev = ev
        if len(live) == 0:
            self._ev = ev
            return
        before = t - h / self.scene.dt
        s_rec, d_rec, v_rec, a_rec = self._recorded(before)
        s_to, _, v_to, _ = self._recorded(t)
        length, width = self.length[live], self.width[live]
        s, v = self.s[live], self.v[live]
        d = self._lateral(d_rec)[live]
        attached = self.attached[live]
        ev_speed = float(self._ev[1] * np.cos(self._ev[4]))
        # the EV's lateral extent along the road: its box turned by its heading (a slow EV pulling
        # out at an angle sweeps its rear corner into the lane it leaves)
        ev_extent = self.ev_length * abs(np.sin(self._ev[4])) + self.ev_width * abs(np.cos(self._ev[4]))
        # the situation now: the EV and every active vehicle
        now_gap, now_v = _leaders(s, d, length, width, np.concatenate([[self._ev[0]], s]),
                                  np.concatenate([[self._ev[2]], d]), np.concatenate([[ev_speed], v]),
                                  np.concatenate([[self.ev_length], length]), np.concatenate([[ev_extent], width]),
                                  np.arange(len(live)) + 1, p.lateral_margin)
        desired = np.maximum(np.nan_to_num(v_rec[live], nan=v), 1.0)
        a_now = _idm(p, v, desired, now_gap, now_v)
        # the situation the recording had: every recorded vehicle, the replaced one included
        known = np.isfinite(s_rec[live])
        rec = np.flatnonzero(np.isfinite(s_rec) & np.isfinite(d_rec))
        self_col = np.searchsorted(rec, live)
        self_col = np.where((self_col < len(rec)) & (rec[np.minimum(self_col, len(rec) - 1)] == live), self_col, -1)
        mine_s, mine_d = np.nan_to_num(s_rec[live]), np.where(np.isfinite(d_rec[live]), d_rec[live], d)
        mine_v = np.nan_to_num(v_rec[live], nan=v)
        # the replaced vehicle had the EV's size then, turned by its recorded heading, so that an EV on
        # its recording meets the situation the recording had
        rec_length, rec_width = self.length[rec].copy(), self.width[rec].copy()
        replaced = np.flatnonzero(rec == self._replaced)
        if len(replaced):
            heading = self._recorded_heading(before)
            rec_length[replaced] = self.ev_length
            rec_width[replaced] = self.ev_length * abs(np.sin(heading)) + self.ev_width * abs(np.cos(heading))
        rec_gap, rec_v = _leaders(mine_s, mine_d, length, width, s_rec[rec], d_rec[rec], v_rec[rec],
                                  rec_length, rec_width, self_col, p.lateral_margin)
        a_then = _idm(p, mine_v, desired, rec_gap, rec_v)
        reaction = np.minimum(a_now - a_then, 0.0)
        pull = p.track_s * (np.nan_to_num(s_rec[live]) - s) + p.track_v * (np.nan_to_num(v_rec[live]) - v)
        a_known = np.nan_to_num(a_rec[live]) + np.where(attached, 0.0, np.minimum(pull, p.max_accel)) + reaction
        a_known = np.where(attached, a_known, np.minimum(a_known, a_now))  # no catching up into what is ahead
        a_unknown = np.minimum(np.minimum(p.track_v * (desired - v), p.max_accel), a_now)
        a = np.clip(np.where(known, a_known, a_unknown), -p.max_decel, None)
        reacting = reaction < -REACTION_MPS2
        v_new = np.maximum(v + a * h, 0.0)
        s_new = s + 0.5 * (v + v_new) * h
        # attached and not reacting: exactly the recording; back near it with nothing in the way: attached again
        target_known = np.isfinite(s_to[live])
        close = target_known & (np.abs(s_new - np.nan_to_num(s_to[live])) < p.attach_m) & \
            (np.abs(v_new - np.nan_to_num(v_to[live])) < p.attach_mps)
        attach = target_known & ~reacting & (attached | close)
        s_new = np.where(attach, np.nan_to_num(s_to[live]), s_new)
        v_new = np.where(attach, np.nan_to_num(v_to[live]), v_new)
        self.s[live], self.v[live], self.a[live] = s_new, v_new, a
        self.attached[live] = attach
        done = ~attach & (s_new >= self.path_end[live])
        self.active[live[done]] = False
        self.left[live[done]] = True
        self._ev = ev

    def _on_path(self, cols: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64],
                                                          NDArray[np.float64], NDArray[np.float64],
                                                          NDArray[np.float64]]:
        """Where the vehicles ``cols`` ``(D,)`` are on their recorded paths at their current ``s``: the scene
        rows before and after ``(D,)``, the weight of the after row, ``s`` [m], ``d`` [m] and ``dd/ds``."""
        path_s = self.table.s[:, cols]
        s = self.s[cols]
        valid = np.isfinite(path_s)
        before = np.where(valid & (path_s <= s[None]), np.arange(len(path_s))[:, None], -1).max(axis=0)
        first = np.argmax(valid, axis=0)
        last = len(path_s) - 1 - np.argmax(valid[::-1], axis=0)
        lo = np.where(before < 0, first, before)
        hi = np.minimum(lo + 1, last)
        s_lo, s_hi = path_s[lo, np.arange(len(cols))], path_s[hi, np.arange(len(cols))]
        span = s_hi - s_lo
        w = np.where(span > 1e-6, np.clip((s - s_lo) / np.where(span > 1e-6, span, 1.0), 0.0, 1.0), 0.0)
        d_lo, d_hi = self.table.d[lo, cols], self.table.d[hi, cols]
        slope = np.where(span > 1e-6, (d_hi - d_lo) / np.where(span > 1e-6, span, 1.0), 0.0)
        return self.table.row[lo, cols], self.table.row[hi, cols], w, s, (1.0 - w) * d_lo + w * d_hi, slope

    def _snapshot(self) -> Snapshot:
        """The active vehicles now: recorded rows for the attached, their paths at their ``s`` for the others."""
        scene, t = self.scene, self._index(self.step)
        attached = np.flatnonzero(self.active & self.attached)
        rows = self.table.row[min(t, len(self.table.row) - 1), attached]
        detached = np.flatnonzero(self.active & ~self.attached)
        lo, hi, w, s, d, slope = self._on_path(detached)
        kin_lo, kin_hi = scene.kinematics[lo], scene.kinematics[hi]
        kin = kin_lo + w[:, None] * (kin_hi - kin_lo)
        heading = np.where(w < 0.5, kin_lo[:, 2], kin_hi[:, 2])
        kin[:, 2] = heading
        speed = self.v[detached] * np.sqrt(1.0 + slope**2)
        kin[:, 3], kin[:, 4] = speed * np.cos(heading), speed * np.sin(heading)
        kin[:, 5], kin[:, 6] = self.a[detached] * np.cos(heading), self.a[detached] * np.sin(heading)
        lanelet = np.where(w < 0.5, scene.lanelet[lo], scene.lanelet[hi])
        moved = Snapshot(VehicleStates(self.table.track_id[detached], kin, self.length[detached], self.width[detached],
                                       lanelet), s, d, self.v[detached], self.v[detached] * slope,
                         np.full(len(detached), NO_ROW, np.int64))
        recorded = Snapshot.of_rows(scene, rows)
        return _concat(recorded, moved)


def _idm(p: IdmParams, v: NDArray[np.float64], desired: NDArray[np.float64], gap: NDArray[np.float64],
         lead_v: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(N,)`` the IDM's acceleration [m/s^2] at speed ``v`` towards ``desired`` [m/s], behind a leader
    ``gap`` [m] ahead (bumper to bumper; inf: none) at ``lead_v`` [m/s]."""
    interaction = p.standstill_gap + np.maximum(
        v * p.time_gap + v * (v - lead_v) / (2.0 * np.sqrt(p.max_accel * p.comfort_decel)), 0.0)
    follow = np.where(np.isfinite(gap), (interaction / np.where(np.isfinite(gap), gap, 1.0)) ** 2, 0.0)
    return p.max_accel * (1.0 - (v / desired) ** p.delta - follow)


def _leaders(s: NDArray[np.float64], d: NDArray[np.float64], length: NDArray[np.float64],
             width: NDArray[np.float64], o_s: NDArray[np.float64], o_d: NDArray[np.float64],
             o_v: NDArray[np.float64], o_length: NDArray[np.float64], o_width: NDArray[np.float64],
             self_col: NDArray[np.int64], margin: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """For ``N`` vehicles at ``(s, d)`` [m], the bumper gap [m] (at least 0.1; inf: none) to the nearest of
    ``K`` others ``o_*`` ahead whose footprint overlaps theirs laterally (``margin`` [m] added), and its
    speed [m/s]; ``self_col`` ``(N,)``: each vehicle's own column among the others (-1: none)."""
    overlap = np.abs(d[:, None] - o_d[None]) < 0.5 * (width[:, None] + o_width[None]) + margin
    ahead = (o_s[None] > s[:, None]) & overlap
    mine = self_col >= 0
    ahead[np.flatnonzero(mine), self_col[mine]] = False
    gap = np.where(ahead, np.maximum(o_s[None] - s[:, None] - 0.5 * (length[:, None] + o_length[None]), 0.1),
                   np.inf)
    nearest = np.argmin(gap, axis=1) if gap.shape[1] else np.zeros(len(s), np.int64)
    if gap.shape[1] == 0:
        return np.full(len(s), np.inf), np.zeros(len(s))
    return gap[np.arange(len(s)), nearest], o_v[nearest]


def _concat(a: Snapshot, b: Snapshot) -> Snapshot:
    """Two snapshots as one (``a``'s vehicles first)."""
    states = VehicleStates(np.concatenate([a.track_id, b.track_id]),
                           np.concatenate([a.kinematics, b.kinematics]), np.concatenate([a.length, b.length]),
                           np.concatenate([a.width, b.width]), np.concatenate([a.lanelet, b.lanelet]))
    return Snapshot(states, np.concatenate([a.s, b.s]), np.concatenate([a.d, b.d]), np.concatenate([a.vs, b.vs]),
                    np.concatenate([a.vd, b.vd]), np.concatenate([a.rows, b.rows]))
