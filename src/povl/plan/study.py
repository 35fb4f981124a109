"""``povl plan``: the planning study over the test recordings (the paper's Table II protocol).

Every scenario (a merging vehicle replaced by the EV at one start step) is run once per forecaster
(GT, CV, POVL) with the same planner; scenarios run in parallel in a process pool. Outputs::

    steps.csv       one row per closed-loop step: clearance, iTTC, jerk, force, slack, fail-safe,
                    solve and plan() time, ...
    scenarios.csv   one row per scenario and forecaster: merged (and whether the recorded driver
                    had), collided and whose fault, left the road, fail-safe steps, main lane 1's density
    metrics.json    the tables below as numbers, with the settings
    table.md        Table II (iTTC, jerk, |F_u| per distance bin), the outcome summary and the merges
                    per density stratum
    figures/        plan_scenario.png, plan_controls.png, potential_field.png
"""

from __future__ import annotations

import json
import multiprocessing
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from tqdm import tqdm

from povl.atomic import atomic_path, config_hash, write_json_atomic, write_text_atomic
from povl.errors import PovlInputError
from povl.features import FeatureConfig, open_prepared
from povl.plan.closed_loop import ClosedLoop, ClosedLoopParams, ScenarioTrace
from povl.plan.forecast import Forecaster, GroundTruthForecaster, ModelForecaster, NoisyGroundTruthForecaster
from povl.plan.mpc import PLANNER_VERSION
from povl.plan.scenarios import RecordingScene, Scenario, find_merge_scenarios, find_scenarios, load_scene, road_keys
from povl.plan.step_log import log_name
from povl.plan.study_tables import (
    COMFORT_ACCEL,
    COMFORT_JERK,
    PAIRED_METRICS,
    TTC_BOUND_S,
    lag_stratum,
    outcome_table,
    paired_table,
    sensitivity_table,
)
from povl.plan.sumo_world import SumoWorld, recording_spec
from povl.plan.world import ReplayWorld, World

DISTANCE_BINS_M = (3.0, 5.0, 7.0, 10.0, 20.0, 30.0, 50.0)
DENSITY_BINS = (10.0, 25.0)  # main lane 1's vehicles per km: free, medium, dense
SLACK_USED_M = 0.05  # a constraint's slack above this [m] counts as used
METRICS = (("ittc", "iTTC [1/s]"), ("jerk", "jerk [m/s³]"), ("force_kN", "force [kN]"))

WORLDS = ("replay", "sumo")

_WORKER: dict[str, Any] = {}


def cv_error_scale(recordings: Sequence[Any], config: FeatureConfig, seed: int = 0) -> NDArray[np.float64] | None:
    """``(H, 2)`` constant velocity's per-step error scale [m] on the train split (``None`` without one)."""
    from povl.eval.evaluate import calibration_batch
    from povl.models import KinematicPredictor

    calib = calibration_batch(list(recordings), config, seed)
    if calib is None:
        return None
    cv = KinematicPredictor("cv", config.horizon, 1.0 / config.sample_rate_hz)
    cv.calibrate(calib)
    return cv.sigma


def make_forecasters(checkpoint: Path | None, config: FeatureConfig, cv_sigma: NDArray[np.float64] | None = None,
                     fixed_checkpoint: Path | None = None, noise_levels: Sequence[float] = (),
                     ground_truth: bool = True) -> list[Forecaster]:
    """GT, GT with Gaussian noise of each of ``noise_levels`` [m] (only with ``ground_truth``: a reactive
    world has none), CV (with the per-step error scale ``cv_sigma``, :func:`cv_error_scale`; unit
    without), POVL given a checkpoint, and the fixed-length transformer given ``fixed_checkpoint``
    (``FL``: CV until a vehicle has been observed for 15 steps). Vehicles observed once get CV."""
    from povl.models import KinematicPredictor, NeuralPredictor, load_checkpoint

    cv = KinematicPredictor("cv", config.horizon, 1.0 / config.sample_rate_hz, sigma=cv_sigma)
    out: list[Forecaster] = [GroundTruthForecaster(config.horizon)] if ground_truth else []
    out += [NoisyGroundTruthForecaster(config.horizon, level) for level in noise_levels] if ground_truth else []
    out.append(ModelForecaster(cv, config, fallback=cv))
    if checkpoint is not None:
        model, _ = load_checkpoint(checkpoint)
        out.append(ModelForecaster(NeuralPredictor(model, name="POVL"), config, fallback=cv))
    if fixed_checkpoint is not None:
        model, _ = load_checkpoint(fixed_checkpoint)
        out.append(ModelForecaster(NeuralPredictor(model, name="FL"), config, min_length=config.max_observation,
                                   fallback=cv))
    return out


def _init_worker(prepared_dir: str, checkpoint: str | None, params: ClosedLoopParams,
                 cv_sigma: NDArray[np.float64] | None, fixed_checkpoint: str | None = None,
                 noise_levels: Sequence[float] = (), log_dir: str | None = None, world: str = "replay") -> None:
    import torch

    torch.set_num_threads(1)
    manifest, recordings = open_prepared(prepared_dir)
    config = FeatureConfig.from_json(manifest["config"])
    _WORKER.update(
        records={r["recording_id"]: r for r in manifest["recordings"]},
        prepared={r.recording_id: r for r in recordings},
        dt=1.0 / config.sample_rate_hz,
        forecasters=make_forecasters(Path(checkpoint) if checkpoint else None, config, cv_sigma,
                                     Path(fixed_checkpoint) if fixed_checkpoint else None, noise_levels,
                                     ground_truth=world == "replay"),
        loop=ClosedLoop(params, config),
        log_dir=Path(log_dir) if log_dir else None,
        scenes={},
        world=world,
        worlds={},
    )


def _scene(recording_id: int, road_key: int) -> RecordingScene:
    scenes: dict[tuple[int, int], RecordingScene] = _WORKER["scenes"]
    if (recording_id, road_key) not in scenes:
        scenes.clear()  # scenarios arrive grouped by recording and carriageway: keep one in memory
        scenes[recording_id, road_key] = load_scene(_WORKER["prepared"][recording_id],
                                                    _WORKER["records"][recording_id], _WORKER["dt"], road_key)
    return scenes[recording_id, road_key]


def _world(scene: RecordingScene, scenario: Scenario) -> World:
    """The worker's world for ``scenario``: the replay of ``scene``, or its recording's SUMO co-simulation
    (one at a time: libsumo runs one simulation per process)."""
    if _WORKER["world"] == "replay":
        return ReplayWorld(scene)
    worlds: dict[tuple[int, int], World] = _WORKER["worlds"]
    key = (scenario.recording_id, scenario.road_key)
    if key not in worlds:
        for old in worlds.values():
            old.close()
        worlds.clear()
        vehicle = _WORKER["loop"].params.mpc.vehicle
        worlds[key] = SumoWorld.of_record(scene, _WORKER["records"][scenario.recording_id],
                                          (vehicle.length, vehicle.width))
    return worlds[key]


def _run_scenario(scenario: Scenario) -> list[dict[str, Any]]:
    scene = _scene(scenario.recording_id, scenario.road_key)
    loop: ClosedLoop = _WORKER["loop"]
    log_dir: Path | None = _WORKER.get("log_dir")
    world = _world(scene, scenario)
    traces = [loop.run(scene, scenario, f, record=log_dir is not None, world=world) for f in _WORKER["forecasters"]]
    if log_dir is not None:
        from povl.plan.step_log import write_log

        write_log(log_dir, scene, scenario, traces)
    return [summarise_trace(trace, _WORKER["dt"], loop.params.ttc_horizon_s) for trace in traces]


def summarise_trace(trace: ScenarioTrace, dt: float, ttc_horizon_s: float) -> dict[str, Any]:
    """The per-step metrics and the outcome of one trace (control steps of ``dt`` [s], times to collision
    looked for up to ``ttc_horizon_s``), as plain arrays."""
    s = trace.scenario
    return {
        "forecaster": trace.forecaster, "recording_id": s.recording_id, "track_id": s.track_id,
        "start_step": s.start_step, "start_offset": s.start_offset, "road": s.road_key, "ramp": s.ramp,
        "clearance_m": trace.clearance, "ittc": trace.ittc, "jerk": trace.jerk,
        "force_kN": np.abs(trace.controls[:, 0]) / 1000.0, "steer_rad": trace.controls[:, 1],
        "solved": trace.solved, "failsafe": trace.failsafe, "slack_m": trace.slack,
        "solve_ms": trace.solve_time_s * 1000.0, "plan_ms": trace.plan_time_s * 1000.0,
        "collision": trace.collision, "at_fault": trace.at_fault, "off_road": trace.off_road,
        "merged": trace.merged, "merge_step": trace.merge_step, "recorded_merged": trace.recorded_merged,
        "density": trace.density, "ttc_s": trace.ttc, "plan_distance_m": trace.plan_distance,
        "commit_step": trace.commit_step, "recently_observed": trace.recently_observed, "lag_gap_s": trace.lag_gap_s,
        "recorded_merge_step": s.recorded_merge_step, "accel": np.diff(trace.states[:, 1]) / dt,
        "distance_m": float(trace.states[-1, 0] - trace.states[0, 0]), "dt": dt, "ttc_horizon_s": ttc_horizon_s,
    }


def scenarios_of(prepared_dir: Path, start_offsets: Sequence[int] | None, max_scenarios: int | None,
                 split: str = "test") -> list[Scenario]:
    """All scenarios of a split's recordings, or ``max_scenarios`` of them spread evenly over the list:
    the merge-containing ones (``start_offsets`` ``None``), else the paper's 5-s ones at each offset."""
    manifest, recordings = open_prepared(prepared_dir)
    config = FeatureConfig.from_json(manifest["config"])
    records = {r["recording_id"]: r for r in manifest["recordings"]}
    out: list[Scenario] = []
    for prepared in recordings:
        if prepared.split == split:
            for key in road_keys(prepared):
                scene = load_scene(prepared, records[prepared.recording_id], 1.0 / config.sample_rate_hz, key)
                if start_offsets is None:
                    out += find_merge_scenarios(scene, road_key=key)
                else:
                    out += find_scenarios(scene, tuple(start_offsets), road_key=key)
    if max_scenarios is not None and len(out) > max_scenarios:
        keep = np.unique(np.linspace(0, len(out) - 1, max_scenarios).round().astype(int))
        out = [out[i] for i in keep]
    return out


def run_study(
    prepared_dir: Path,
    out_dir: Path,
    checkpoint: Path | None,
    start_offsets: Sequence[int] | None = None,
    max_scenarios: int | None = None,
    workers: int | None = None,
    params: ClosedLoopParams | None = None,
    fixed_checkpoint: Path | None = None,
    noise_levels: Sequence[float] = (),
    figures: bool = True,
    log_steps: bool = False,
    world: str = "replay",
) -> dict[str, Any]:
    """Run every scenario with every forecaster; write tables and figures to ``out_dir``.

    ``world``: ``replay`` (the others replay their recording) or ``sumo`` (SUMO's drivers react to the
    EV, :mod:`povl.plan.sumo_world`; there is no ground truth there, so no GT forecasters).

    Scenarios contain the merge (``start_offsets`` ``None``) or are the paper's 5-s ones from each
    start offset. Each scenario's results are written to ``out_dir/scenarios/`` as it finishes, so an
    interrupted study resumes where it stopped (with the same settings). With ``log_steps`` every
    scenario's per-step log goes to ``out_dir/log/`` (:mod:`povl.plan.step_log`).
    """
    params = params or ClosedLoopParams()
    for folder in (checkpoint, fixed_checkpoint):
        if folder is not None:
            if not (Path(folder) / "config.json").is_file():
                raise PovlInputError(f"{folder}: not a checkpoint folder (no config.json)")
            from povl.models import load_checkpoint, require_matching_features

            _, meta = load_checkpoint(folder)  # a corrupt one fails here, with its one-line error, not in a worker
            require_matching_features(meta, open_prepared(prepared_dir)[0], folder)
    if world not in WORLDS:
        raise PovlInputError(f"unknown world {world!r}: one of {', '.join(WORLDS)}")
    if world != "replay" and noise_levels:
        raise PovlInputError("the sensitivity check needs ground truth, which only the replay world has")
    scenarios = scenarios_of(prepared_dir, start_offsets, max_scenarios)
    if not scenarios:
        raise PovlInputError(f"{prepared_dir}: the test recordings have no vehicle merging from an acceleration lane")
    manifest, recordings = open_prepared(prepared_dir)
    if world == "sumo":  # a recording the co-simulation cannot rebuild fails here, in one line
        records = {r["recording_id"]: r for r in manifest["recordings"]}
        for recording_id in sorted({s.recording_id for s in scenarios}):
            recording_spec(records[recording_id])
    cv_sigma = cv_error_scale(recordings, FeatureConfig.from_json(manifest["config"]))  # once, not per worker
    init = (str(prepared_dir), str(checkpoint) if checkpoint else None, params, cv_sigma,
            str(fixed_checkpoint) if fixed_checkpoint else None, tuple(noise_levels),
            str(out_dir / "log") if log_steps else None, world)
    stored_params = asdict(params)
    if not params.occlusion:  # results stored before the occlusion model existed stay valid
        stored_params.pop("occlusion")
    store = ResultStore(out_dir / "scenarios", {
        "params": stored_params, "checkpoint": str(checkpoint), "fixed": str(fixed_checkpoint),
        "noise": list(noise_levels), "offsets": None if start_offsets is None else list(start_offsets),
        "planner": PLANNER_VERSION, "data": [r["key"] for r in manifest["recordings"]],
        **({"world": world} if world != "replay" else {}),  # replay results stored before worlds existed stay valid
    })
    results_by: dict[Scenario, list[dict[str, Any]]] = {s: store.load(s) for s in scenarios}
    logged = (lambda s: (out_dir / "log" / log_name(s)).is_file()) if log_steps else (lambda s: True)
    todo = [s for s, r in results_by.items() if r is None or not logged(s)]
    workers = max(1, min(workers or os.cpu_count() or 1, max(len(todo), 1)))
    progress = tqdm(total=len(scenarios), initial=len(scenarios) - len(todo), desc="plan", unit="scenario")
    if todo and workers == 1:
        _init_worker(*init)
        for scenario in todo:
            results_by[scenario] = store.save(scenario, _run_scenario(scenario))
            progress.update()
        for opened in _WORKER["worlds"].values():
            opened.close()
        _WORKER["worlds"].clear()
    elif todo:
        # one BLAS/OpenMP thread per worker: the solver's linear algebra otherwise spins a second
        # thread in every process, and two workers on two cores run at half speed
        for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(name, "1")
        context = multiprocessing.get_context("spawn")  # fresh processes read those variables at start
        with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker, initargs=init) as pool:
            for scenario, chunk in zip(todo, pool.map(_run_scenario, todo, chunksize=2), strict=True):
                results_by[scenario] = store.save(scenario, chunk)
                progress.update()
    progress.close()
    results = [r for s in scenarios for r in results_by[s]]  # type: ignore[union-attr]
    steps, outcomes = step_table(results), scenario_table(results)
    names = list(dict.fromkeys(r["forecaster"] for r in results))
    metrics = {
        "scenarios": len(scenarios),
        "world": world,
        "scenario_kind": "merge" if start_offsets is None else "paper",
        "start_offsets_steps": None if start_offsets is None else list(start_offsets),
        "distance_bins_m": list(DISTANCE_BINS_M),
        "forecasters": names,
        "table_ii": table_ii(steps, names),
        "summary": summary_table(steps, outcomes, names),
        "closed_loop": outcome_table(outcomes, steps, names),
        "paired": {f"CV-{other}": paired_table(outcomes, "CV", other) for other in ("POVL", "FL") if other in names},
        "merges_by_density": merge_table(outcomes, names),
        "params": asdict(params),
    }
    if noise_levels:
        metrics["sensitivity"] = sensitivity_table(outcomes, ["GT", *(f"GT+{v:g}m" for v in noise_levels), "CV"])
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_dir / "steps.csv") as tmp:
        steps.to_csv(tmp, index=False)
    with atomic_path(out_dir / "scenarios.csv") as tmp:
        outcomes.to_csv(tmp, index=False)
    write_json_atomic(out_dir / "metrics.json", metrics)
    write_text_atomic(out_dir / "table.md", markdown_tables(metrics))
    if figures:
        from povl.plan.figures import plot_study_figures

        plot_study_figures(prepared_dir, checkpoint, scenarios, outcomes, out_dir / "figures", params, cv_sigma,
                           world)
    return metrics


class ResultStore:
    """Per-scenario results on disk (JSON), keyed by the study's settings: a rerun with the same
    settings reads what is there and runs the rest."""

    def __init__(self, folder: Path, settings: dict[str, Any]) -> None:
        self.folder = folder
        self.key = config_hash(settings)

    def _path(self, s: Scenario) -> Path:
        return self.folder / f"r{s.recording_id}_k{s.road_key}_t{s.track_id}_s{s.start_step}.json"

    def load(self, scenario: Scenario) -> list[dict[str, Any]] | None:
        """The scenario's stored results, or ``None`` (none, other settings, or unreadable)."""
        try:
            payload = json.loads(self._path(scenario).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if payload.get("key") != self.key:
            return None
        return [{k: np.asarray(v) if isinstance(v, list) else v for k, v in r.items()} for r in payload["results"]]

    def save(self, scenario: Scenario, results: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """Store a scenario's results (atomically) and return them."""
        self.folder.mkdir(parents=True, exist_ok=True)
        plain = [{k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in r.items()} for r in results]
        write_text_atomic(self._path(scenario), json.dumps({"key": self.key, "results": plain}))
        return results


def step_table(results: list[dict[str, Any]]) -> pd.DataFrame:
    """One row per closed-loop step of every trace."""
    frames = []
    for r in results:
        k = len(r["ittc"])
        frames.append(pd.DataFrame({
            "forecaster": r["forecaster"], "recording_id": r["recording_id"], "track_id": r["track_id"],
            "start_offset": r["start_offset"], "k": np.arange(k), "clearance_m": r["clearance_m"],
            "ittc": r["ittc"], "jerk": r["jerk"], "force_kN": r["force_kN"],
            "steer_rad": r["steer_rad"], "solved": r["solved"], "failsafe": r["failsafe"],
            "slack_leader_m": r["slack_m"][:, 0], "slack_lag_m": r["slack_m"][:, 1], "slack_road_m": r["slack_m"][:, 2],
            "solve_ms": r["solve_ms"], "plan_ms": r["plan_ms"], "collision": r["collision"],
            "at_fault": r["at_fault"], "off_road": r["off_road"], "ttc_s": r["ttc_s"],
            "plan_distance_m": r["plan_distance_m"],
        }))
    return pd.concat(frames, ignore_index=True)


def scenario_table(results: list[dict[str, Any]]) -> pd.DataFrame:
    """One row per trace: its outcome (a collision's fault is that of its first contact)."""
    rows = []
    for r in results:
        collision = np.asarray(r["collision"], bool)
        first_at_fault = bool(collision.any()) and bool(np.asarray(r["at_fault"])[np.argmax(collision)])
        rows.append({
            "forecaster": r["forecaster"], "recording_id": r["recording_id"], "track_id": r["track_id"],
            "road": r["road"], "ramp": r["ramp"],
            "start_step": r["start_step"], "start_offset": r["start_offset"], "steps": len(r["ittc"]),
            "merged": r["merged"], "merge_step": r["merge_step"], "recorded_merged": r["recorded_merged"],
            "density_veh_km": r["density"], "density_stratum": density_stratum(r["density"]),
            "collided": bool(collision.any()), "at_fault": first_at_fault,
            "off_road": bool(np.any(r["off_road"])),
            "failures": int(np.sum(~np.asarray(r["solved"], bool))),
            "failsafe_steps": int(np.sum(r["failsafe"])),
            "slack_steps": int(np.sum(np.asarray(r["slack_m"]).max(axis=1, initial=0.0) > SLACK_USED_M)),
            "min_clearance_m": float(np.min(r["clearance_m"])) if len(r["clearance_m"]) else np.inf,
            **_closed_loop_metrics(r),
        })
    return pd.DataFrame(rows)


def _closed_loop_metrics(r: dict[str, Any]) -> dict[str, Any]:
    """The nuPlan-like per-scenario metrics of one result (:mod:`povl.plan.study_tables`)."""
    ttc = np.asarray(r["ttc_s"], np.float64)
    accel, jerk = np.asarray(r["accel"], np.float64), np.asarray(r["jerk"], np.float64)
    cap = float(r["ttc_horizon_s"])  # "no contact within the look-ahead" counts as the look-ahead
    min_ttc = float(np.minimum(ttc, cap).min()) if len(ttc) else cap
    merge_step = int(r["merge_step"])
    comfortable = bool(((accel >= COMFORT_ACCEL[0]) & (accel <= COMFORT_ACCEL[1])).all()
                       and (np.nan_to_num(jerk) <= COMFORT_JERK).all())
    return {
        "min_ttc_s": min_ttc, "ttc_within_bound": min_ttc >= TTC_BOUND_S,
        "mean_jerk": float(np.nanmean(jerk)) if np.isfinite(jerk).any() else np.nan,
        "comfortable": comfortable, "drivable": not bool(np.any(r["off_road"])),
        "merge_time_s": (merge_step + 1) * float(r["dt"]) if merge_step >= 0 else np.nan,
        "distance_m": float(r["distance_m"]), "commit_step": int(r["commit_step"]),
        "recently_observed": bool(r["recently_observed"]), "lag_gap_s": float(r["lag_gap_s"]),
        "lag_stratum": lag_stratum(float(r["lag_gap_s"])), "recorded_merge_step": int(r["recorded_merge_step"]),
    }


def density_stratum(density: float) -> str:
    """The density stratum label of main lane 1's vehicles per km."""
    low, high = DENSITY_BINS
    return f"< {low:g}/km" if density < low else f"{low:g}–{high:g}/km" if density < high else f"≥ {high:g}/km"


def merge_table(outcomes: pd.DataFrame, names: Sequence[str]) -> list[dict[str, Any]]:
    """Per density stratum: scenarios, the recorded drivers' merges and each forecaster's within the same steps."""
    rows = []
    low, high = DENSITY_BINS
    for label in (density_stratum(0.0), density_stratum(low), density_stratum(high)):
        part = outcomes[outcomes["density_stratum"] == label]
        first = part[part["forecaster"] == names[0]] if len(names) else part
        row: dict[str, Any] = {"stratum": label, "scenarios": len(first),
                               "recorded_merged": int(first["recorded_merged"].sum())}
        for name in names:
            row[f"merged_{name}"] = int(part.loc[part["forecaster"] == name, "merged"].sum())
        rows.append(row)
    return rows


def table_ii(steps: pd.DataFrame, names: Sequence[str]) -> list[dict[str, Any]]:
    """The paper's Table II: per distance bin, iTTC, mean |jerk| and mean |F_u| per forecaster.

    A step is in bin ``< D`` when the nearest vehicle within 50 m of the EV is within ``D`` [m] of the
    EV's planned trajectory at that step (its 5-s plan, as a polyline); row ``"all"`` takes every
    step. iTTC is the inverse of the average time to collision over the bin's steps that have one
    (:meth:`ClosedLoop._ttc`: boxes at constant velocity within 5 s), 0 without any. ``improvement_%``
    is ``(CV - POVL) / CV`` (positive: POVL lower).
    """
    rows = []
    for bound in (*DISTANCE_BINS_M, np.inf):
        inside = steps[steps["plan_distance_m"] < bound] if np.isfinite(bound) else steps
        row: dict[str, Any] = {"plan_distance_below_m": "all" if np.isinf(bound) else bound}
        finite = inside[np.isfinite(inside["ttc_s"])]
        mean_ttc = finite.groupby("forecaster")["ttc_s"].mean()
        counts = inside.groupby("forecaster")["ttc_s"].count()
        for name in names:
            ttc = float(mean_ttc.get(name, np.nan))
            row[f"ittc_{name}"] = 1.0 / ttc if np.isfinite(ttc) and ttc > 0 else 0.0
            row[f"steps_{name}"] = int(counts.get(name, 0))
            row[f"steps_with_ttc_{name}"] = int((finite["forecaster"] == name).sum())
        for key in ("jerk", "force_kN"):
            means = inside.groupby("forecaster")[key].mean()
            for name in names:
                row[f"{key}_{name}"] = float(means.get(name, np.nan))
        for key, _ in METRICS:
            cv, povl = row.get(f"{key}_CV", np.nan), row.get(f"{key}_POVL", np.nan)
            row[f"{key}_improvement_%"] = float(100.0 * (cv - povl) / cv) if cv and np.isfinite(povl) else np.nan
        rows.append(row)
    return rows


def summary_table(steps: pd.DataFrame, outcomes: pd.DataFrame, names: Sequence[str]) -> list[dict[str, Any]]:
    """Per forecaster: merges, collisions by fault, road departures, fail-safe and slack use, solver
    failures and the solve and whole ``plan()`` times."""
    rows = []
    for name in names:
        s, o = steps[steps["forecaster"] == name], outcomes[outcomes["forecaster"] == name]
        slack = s[["slack_leader_m", "slack_lag_m", "slack_road_m"]].to_numpy().max(axis=1, initial=0.0)
        rows.append({
            "forecaster": name, "scenarios": len(o), "steps": len(s),
            "merged": int(o["merged"].sum()), "recorded_merged": int(o["recorded_merged"].sum()),
            "collisions": int(o["collided"].sum()), "at_fault": int(o["at_fault"].sum()),
            "not_at_fault": int((o["collided"] & ~o["at_fault"]).sum()),
            "off_road": int(o["off_road"].sum()), "failsafe_steps": int(s["failsafe"].astype(bool).sum()),
            "slack_steps": int((slack > SLACK_USED_M).sum()),
            "solver_failures": int((~s["solved"].astype(bool)).sum()),
            "solve_median_ms": float(s["solve_ms"].median()), "solve_p95_ms": float(s["solve_ms"].quantile(0.95)),
            "plan_median_ms": float(s["plan_ms"].median()), "plan_p95_ms": float(s["plan_ms"].quantile(0.95)),
            "min_clearance_m": float(o["min_clearance_m"].min()),
        })
    return rows


def _fmt(value: Any, digits: int = 3) -> str:
    return "–" if value is None or (isinstance(value, float) and not np.isfinite(value)) else f"{value:.{digits}f}"


def _markdown(rows: Sequence[dict[str, Any]], keys: Sequence[str], digits: int = 2) -> list[str]:
    """A Markdown table of ``rows`` with the columns ``keys``."""
    out = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for row in rows:
        out.append("| " + " | ".join(_fmt(row[k], digits) if isinstance(row[k], float) else str(row[k])
                                     for k in keys) + " |")
    return out


def _interval(result: dict[str, Any], digits: int = 3) -> str:
    lo, hi = result["ci95"]
    return "–" if not np.isfinite(result["mean"]) else \
        f"{result['mean']:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"


def markdown_tables(metrics: dict[str, Any]) -> str:
    """Table II, the closed-loop outcomes, the paired differences, the sensitivity check and the
    merges per density stratum, as Markdown."""
    names = metrics["forecasters"]
    has_gain = "CV" in names and "POVL" in names
    head = ["plan distance <"]
    for _, label in METRICS:
        head += [f"{label} {n}" for n in names] + (["(CV−POVL)/CV"] if has_gain else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in metrics["table_ii"]:
        bound = row["plan_distance_below_m"]
        cells = ["all" if bound == "all" else f"{bound:g} m"]
        for key, _ in METRICS:
            cells += [_fmt(row[f"{key}_{n}"]) for n in names]
            if has_gain:
                gain = row[f"{key}_improvement_%"]
                cells.append("–" if not np.isfinite(gain) else f"{gain:+.1f} %")
        lines.append("| " + " | ".join(cells) + " |")
    steps_line = ", ".join(f"{n} {metrics['table_ii'][-1][f'steps_{n}']} "
                           f"({metrics['table_ii'][-1][f'steps_with_ttc_{n}']} with a TTC)" for n in names)
    out = [f"{metrics['scenarios']} scenarios ({metrics['scenario_kind']}). Table II: per bin of the distance "
           "from the EV's planned trajectory to the nearest vehicle within 50 m, iTTC = 1 / mean TTC over the "
           "steps with a time to collision (boxes at constant velocity, 5-s look-ahead), mean |longitudinal "
           f"jerk|, mean |F_u|. Steps per forecaster: {steps_line}.", "", *lines, ""]
    out += ["Closed-loop outcomes (nuPlan-like):", "", *_markdown(metrics["closed_loop"], [
        "forecaster", "scenarios", "at_fault", "at_fault_%_95ci", "collisions", "ttc_within_bound_%",
        "min_ttc_median_s", "drivable_%", "merged_%", "merge_time_median_s", "distance_mean_m", "comfortable_%",
        "mean_jerk", "failsafe_steps",
        "solver_failures", "plan_median_ms", "plan_p95_ms"], 1), ""]
    for pair, rows in metrics.get("paired", {}).items():
        first, second = pair.split("-")
        out += [f"Paired per-scenario differences {first} − {second}, mean [bootstrap 95 % interval] "
                "(at-fault: positive = the second has fewer; min TTC: negative = the second keeps more time; "
                "jerk: positive = the second is smoother):", ""]
        strata_names = list(dict.fromkeys(r["stratum"] for r in rows))
        head = ["stratum", "scenarios", *(label for _, label in _paired_labels())]
        out += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for name in strata_names:
            mine = {r["metric"]: r for r in rows if r["stratum"] == name}
            count = next(iter(mine.values()))["scenarios"]
            out.append(f"| {name} | {count} | " + " | ".join(_interval(mine[label]) for _, label in _paired_labels())
                       + " |")
        out.append("")
    if "sensitivity" in metrics:
        check = metrics["sensitivity"]
        out += [f"Sensitivity check (replay world): {' < '.join(check['order'])} expected; "
                f"ranked in that order: **{'yes' if check['ranked'] else 'no'}**.", "",
                "| forecaster | scenarios | at-fault rate [95 % CI] | mean min TTC [s] [95 % CI] |",
                "|---|---|---|---|"]
        for row in check["rows"]:
            out.append(f"| {row['forecaster']} | {row['scenarios']} | {row['at_fault']:.3f} "
                       f"[{row['at_fault_ci95'][0]:.3f}, {row['at_fault_ci95'][1]:.3f}] | {row['min_ttc_s']:.2f} "
                       f"[{row['min_ttc_s_ci95'][0]:.2f}, {row['min_ttc_s_ci95'][1]:.2f}] |")
        out += ["", "| step | at-fault rate difference | min TTC difference [s] |", "|---|---|---|"]
        for step in check["steps"]:
            out.append(f"| {step['pair']} | {_interval(step['at_fault'])} | {_interval(step['min_ttc_s'], 2)} |")
        out.append("")
    summary = metrics["summary"]
    keys = ["scenarios", "steps", "merged", "recorded_merged", "collisions", "at_fault", "not_at_fault", "off_road",
            "failsafe_steps", "slack_steps", "solver_failures", "solve_median_ms", "solve_p95_ms", "plan_median_ms",
            "plan_p95_ms", "min_clearance_m"]
    out += ["| forecaster | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 1)]
    for row in summary:
        out.append(f"| {row['forecaster']} | " + " | ".join(
            _fmt(row[k], 1) if isinstance(row[k], float) else str(row[k]) for k in keys) + " |")
    merges = metrics["merges_by_density"]
    head = ["main lane 1 density", "scenarios", "recorded drivers merged", *(f"EV merged ({n})" for n in names)]
    out += ["", "Merges within the scenario's steps, per density stratum of main lane 1 at the start:", "",
            "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in merges:
        out.append(f"| {row['stratum']} | {row['scenarios']} | {row['recorded_merged']} | "
                   + " | ".join(str(row[f"merged_{n}"]) for n in names) + " |")
    return "\n".join(out) + "\n"


def _paired_labels() -> tuple[tuple[str, str], ...]:
    return PAIRED_METRICS
