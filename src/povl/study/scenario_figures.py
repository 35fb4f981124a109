"""Figures of the planning study: one scenario's plans and predictions, its control signals, the potential field."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from povl.atomic import save_png
from povl.closed_loop.forecasters import recorded_future
from povl.closed_loop.scenario_runner import ClosedLoopParams, ScenarioTrace
from povl.closed_loop.scenarios import RecordingScene, Scenario
from povl.plan.field import lane_field, road_field, vehicle_field

MARKS_STEPS = (0, 5, 10, 15, 20)  # 1-s marks at 5 Hz
COLOURS = {"GT": "tab:green", "CV": "tab:orange", "POVL": "tab:blue"}


def pick_scenario(scenarios: Sequence[Scenario], outcomes: pd.DataFrame) -> Scenario:
    """The scenario shown: merged with POVL without collision, and the closest interaction among those."""
    ok = outcomes[(outcomes["forecaster"] == outcomes["forecaster"].iloc[-1]) & outcomes["merged"]
                  & ~outcomes["collided"] & (outcomes["steps"] == outcomes["steps"].max())]
    if ok.empty:
        ok = outcomes
    best = ok.sort_values(["min_clearance_m", "recording_id", "track_id", "start_offset"]).iloc[0]
    for s in scenarios:
        if (s.recording_id, s.track_id, s.start_offset) == (best.recording_id, best.track_id, best.start_offset):
            return s
    return scenarios[0]


def plot_study_figures(scene: RecordingScene, scenario: Scenario, traces: dict[str, ScenarioTrace], out_dir: Path,
                       params: ClosedLoopParams) -> None:
    """The three figures of ``scenario`` from its recorded traces (one per forecaster, drawn in order)."""
    plot_scenario(scene, scenario, traces, out_dir / "plan_scenario.png")
    plot_controls(traces, params.mpc.dt, out_dir / "plan_controls.png")
    plot_potential_field(scene, scenario, traces, params, out_dir / "potential_field.png")


def _lane_lines(ax: plt.Axes, scene: RecordingScene, s_range: tuple[float, float]) -> None:
    s = np.linspace(*s_range, 200)
    road = scene.road
    for i in range(road.n_slots + 1):
        edge = i in (0, road.n_slots)
        ax.plot(s, road.boundary_d(i, s), color="0.3" if edge else "0.6", lw=1.2 if edge else 0.8,
                ls="-" if edge else "--")


def _recorded_rows(scene: RecordingScene, track_id: np.ndarray, step: int) -> np.ndarray:
    """Rows of ``scene`` of the vehicles ``track_id`` ``(M,)`` at ``step`` (-1 where not recorded then)."""
    rows = scene.rows_at(step)
    ids = scene.track_id[rows]
    order = np.argsort(ids, kind="stable")
    found = np.minimum(np.searchsorted(ids[order], track_id), max(len(rows) - 1, 0))
    hit = (ids[order][found] == track_id) if len(rows) else np.zeros(len(track_id), bool)
    return np.where(hit, rows[order][found] if len(rows) else -1, -1)


def _world_future(trace: ScenarioTrace, k: int, horizon: int) -> np.ndarray:
    """``(M, horizon, 2)`` where the vehicles perceived at step ``k`` went in the world (NaN once unseen)."""
    seen = trace.perceived[k]
    out = np.full((len(seen), horizon, 2), np.nan)
    for j in range(1, min(horizon, len(trace.perceived) - 1 - k) + 1):
        later = trace.perceived[k + j]
        match = np.flatnonzero(np.isin(later.track_id, seen.track_id))
        index = np.searchsorted(seen.track_id, later.track_id[match], sorter=np.argsort(seen.track_id))
        where = np.argsort(seen.track_id)[index]
        out[where, j - 1] = np.stack([later.s[match], later.d[match]], axis=1)
    return out


def plot_scenario(scene: RecordingScene, scenario: Scenario, traces: dict[str, ScenarioTrace], path: Path) -> None:
    """At each 1-s mark: the EV's plan for each forecaster, POVL's (else CV's) predictions and the recorded
    futures; in a reactive world also where the others really went (they react to the EV)."""
    shown = "POVL" if "POVL" in traces else "CV"
    marks = [k for k in MARKS_STEPS if k < len(traces[shown].plans)]
    fig, axes = plt.subplots(len(marks), 1, figsize=(11, 1.9 * len(marks)), sharex=True, squeeze=False)
    s_all = np.concatenate([t.states[:, 0] for t in traces.values()])
    s_range = (float(s_all.min()) - 40.0, float(s_all.max()) + 60.0)
    trace = traces[shown]
    reactive = trace.world != "replay"
    for ax, k in zip(axes[:, 0], marks, strict=True):
        _lane_lines(ax, scene, s_range)
        t = scenario.start_step + k
        seen = trace.perceived[k]
        ax.scatter(seen.s, seen.d, s=18, c="0.4", marker="s", zorder=3)
        horizon = trace.predictions[k].shape[1]
        rows = _recorded_rows(scene, seen.track_id, t) if reactive else seen.rows
        recorded = recorded_future(scene, np.maximum(rows, 0), horizon)
        recorded[rows < 0] = np.nan
        world = _world_future(trace, k, horizon) if reactive else None
        for j, (truth, pred) in enumerate(zip(recorded, trace.predictions[k], strict=True)):
            ax.plot(truth[:, 0], truth[:, 1], color="k", lw=0.8, ls="--" if reactive else "-",
                    label="recorded future" if j == 0 else None)
            if world is not None:
                ax.plot(world[j, :, 0], world[j, :, 1], color="tab:purple", lw=1.0,
                        label=f"{trace.world} world's future" if j == 0 else None)
            ax.plot(pred[:, 0], pred[:, 1], color=COLOURS.get(shown, "tab:blue"), lw=0.8, ls=":",
                    label=f"{shown} prediction" if j == 0 else None)
        for name, tr in traces.items():
            plan = tr.plans[k]
            ax.plot(plan[:, 0], plan[:, 2], color=COLOURS.get(name, "tab:red"), lw=1.6, label=f"EV plan ({name})")
            ax.scatter(tr.states[k, 0], tr.states[k, 2], color=COLOURS.get(name, "tab:red"), s=30, zorder=4)
        ax.set_ylabel(f"t = {k * scene.dt:.0f} s\nd [m]")
        ax.set_xlim(*s_range)
        edges = np.linspace(*s_range, 50)
        ax.set_ylim(scene.road.boundary_d(0, edges).min() - 2.0, scene.road.boundary_d(scene.road.n_slots, edges).max()
                    + 2.0)
    axes[0, 0].legend(loc="upper left", fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("s along the main carriageway [m]")
    fig.suptitle(f"recording {scenario.recording_id}, EV replaces vehicle {scenario.track_id} "
                 f"(start +{scenario.start_offset * scene.dt:.0f} s on the acceleration lane), {trace.world} world",
                 fontsize=10)
    save_png(fig, path)


def plot_controls(traces: dict[str, ScenarioTrace], dt: float, path: Path) -> None:
    """Applied force [kN] and steering [deg] over time for each forecaster."""
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for name, tr in traces.items():
        t = dt * np.arange(len(tr.controls))
        style = {"color": COLOURS.get(name), "label": name, "lw": 2.0 if name == "POVL" else 1.3}
        axes[0].step(t, tr.controls[:, 0] / 1000.0, where="post", **style)
        axes[1].step(t, np.degrees(tr.controls[:, 1]), where="post", **style)
    axes[0].set_ylabel("force F_u [kN]")
    axes[1].set_ylabel("steering δ_f [deg]")
    axes[1].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend()
    save_png(fig, path)


def plot_potential_field(scene: RecordingScene, scenario: Scenario, traces: dict[str, ScenarioTrace],
                         params: ClosedLoopParams, path: Path) -> None:
    """``V_r + V_l + sum V_o`` at the scenario's first step (obstacles at their current positions)."""
    p = params.mpc
    road = scene.road
    trace = next(iter(traces.values()))
    x0 = trace.states[0]
    track_id = scene.track_id
    rows = scene.rows_at(scenario.start_step)
    rows = rows[track_id[rows] != scenario.track_id]
    s = np.linspace(x0[0] - 60.0, x0[0] + 90.0, 400)
    d = np.linspace(road.boundary_d(0, s).min() - 1.0, road.boundary_d(road.n_slots, s).max() + 1.0, 160)
    ss, dd = np.meshgrid(s, d)
    right = road.boundary_d(0, ss.ravel()).reshape(ss.shape)
    left = road.boundary_d(road.n_slots, ss.ravel()).reshape(ss.shape)
    field = np.asarray(road_field(p.field, dd.ravel(), right.ravel(), left.ravel())).reshape(ss.shape)
    for i in range(1, road.n_slots):
        field += np.asarray(lane_field(p.field, dd, road.boundary_d(i, np.array([x0[0]]))[0]))
    near = rows[np.abs(scene.s[rows] - x0[0]) < 150.0]
    for r in near:
        field += np.asarray(vehicle_field(p.field, ss, dd, scene.s[r], scene.d[r], scene.length[r], scene.width[r]))
    fig, ax = plt.subplots(figsize=(11, 3.2))
    mesh = ax.pcolormesh(ss, dd, np.log10(1.0 + field), shading="auto", cmap="magma")
    fig.colorbar(mesh, ax=ax, label="log10(1 + U_env)")
    ax.scatter(scene.s[near], scene.d[near], s=14, c="w", marker="s", label="other vehicles")
    ax.scatter([x0[0]], [x0[2]], s=40, c="tab:cyan", marker="o", label="EV")
    ax.set_xlim(s[0], s[-1])
    ax.set_xlabel("s [m]")
    ax.set_ylabel("d [m]")
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title("potential field at the scenario's start (road boundaries, lane markings, vehicles)")
    save_png(fig, path)
