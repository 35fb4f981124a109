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

from povl.atomic import atomic_path, write_json_atomic, write_text_atomic
from povl.errors import PovlInputError
from povl.features import FeatureConfig, open_prepared
from povl.plan.closed_loop import ClosedLoop, ClosedLoopParams, ScenarioTrace
from povl.plan.forecast import Forecaster, GroundTruthForecaster, ModelForecaster
from povl.plan.scenarios import RecordingScene, Scenario, find_scenarios, load_scene, road_keys

DISTANCE_BINS_M = (3.0, 5.0, 7.0, 10.0, 20.0, 30.0, 50.0)
DENSITY_BINS = (10.0, 25.0)  # main lane 1's vehicles per km: free, medium, dense
SLACK_USED_M = 0.05  # a constraint's slack above this [m] counts as used
METRICS = (("ittc", "iTTC [1/s]"), ("jerk", "jerk [m/s³]"), ("force_kN", "force [kN]"))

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


def make_forecasters(checkpoint: Path | None, config: FeatureConfig, cv_sigma: NDArray[np.float64] | None = None
                     ) -> list[Forecaster]:
    """GT, CV (with the per-step error scale ``cv_sigma``, :func:`cv_error_scale`; unit without) and, given a
    checkpoint, POVL, as the planner sees them; vehicles observed once get CV."""
    from povl.models import KinematicPredictor, NeuralPredictor, load_checkpoint

    cv = KinematicPredictor("cv", config.horizon, 1.0 / config.sample_rate_hz, sigma=cv_sigma)
    out: list[Forecaster] = [GroundTruthForecaster(config.horizon), ModelForecaster(cv, config, fallback=cv)]
    if checkpoint is not None:
        model, _ = load_checkpoint(checkpoint)
        out.append(ModelForecaster(NeuralPredictor(model, name="POVL"), config, fallback=cv))
    return out


def _init_worker(prepared_dir: str, checkpoint: str | None, params: ClosedLoopParams,
                 cv_sigma: NDArray[np.float64] | None) -> None:
    import torch

    torch.set_num_threads(1)
    manifest, recordings = open_prepared(prepared_dir)
    config = FeatureConfig.from_json(manifest["config"])
    _WORKER.update(
        records={r["recording_id"]: r for r in manifest["recordings"]},
        prepared={r.recording_id: r for r in recordings},
        dt=1.0 / config.sample_rate_hz,
        forecasters=make_forecasters(Path(checkpoint) if checkpoint else None, config, cv_sigma),
        loop=ClosedLoop(params, config),
        scenes={},
    )


def _scene(recording_id: int, road_key: int) -> RecordingScene:
    scenes: dict[tuple[int, int], RecordingScene] = _WORKER["scenes"]
    if (recording_id, road_key) not in scenes:
        scenes.clear()  # scenarios arrive grouped by recording and carriageway: keep one in memory
        scenes[recording_id, road_key] = load_scene(_WORKER["prepared"][recording_id],
                                                    _WORKER["records"][recording_id], _WORKER["dt"], road_key)
    return scenes[recording_id, road_key]


def _run_scenario(scenario: Scenario) -> list[dict[str, Any]]:
    scene = _scene(scenario.recording_id, scenario.road_key)
    loop: ClosedLoop = _WORKER["loop"]
    return [summarise_trace(loop.run(scene, scenario, f)) for f in _WORKER["forecasters"]]


def summarise_trace(trace: ScenarioTrace) -> dict[str, Any]:
    """The per-step metrics and the outcome of one trace, as plain arrays."""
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
        "density": trace.density,
    }


def scenarios_of(prepared_dir: Path, start_offsets: Sequence[int], max_scenarios: int | None,
                 split: str = "test") -> list[Scenario]:
    """All scenarios of a split's recordings, or ``max_scenarios`` of them spread evenly over the list."""
    manifest, recordings = open_prepared(prepared_dir)
    config = FeatureConfig.from_json(manifest["config"])
    records = {r["recording_id"]: r for r in manifest["recordings"]}
    out: list[Scenario] = []
    for prepared in recordings:
        if prepared.split == split:
            for key in road_keys(prepared):
                scene = load_scene(prepared, records[prepared.recording_id], 1.0 / config.sample_rate_hz, key)
                out += find_scenarios(scene, tuple(start_offsets), road_key=key)
    if max_scenarios is not None and len(out) > max_scenarios:
        keep = np.unique(np.linspace(0, len(out) - 1, max_scenarios).round().astype(int))
        out = [out[i] for i in keep]
    return out


def run_study(
    prepared_dir: Path,
    out_dir: Path,
    checkpoint: Path | None,
    start_offsets: Sequence[int] = (0, 5, 10),
    max_scenarios: int | None = None,
    workers: int | None = None,
    params: ClosedLoopParams | None = None,
) -> dict[str, Any]:
    """Run every scenario with GT, CV and (given a checkpoint) POVL; write tables and figures to ``out_dir``."""
    params = params or ClosedLoopParams()
    if checkpoint is not None:
        if not (Path(checkpoint) / "config.json").is_file():
            raise PovlInputError(f"{checkpoint}: not a checkpoint folder (no config.json)")
        from povl.models import load_checkpoint, require_matching_features

        _, meta = load_checkpoint(checkpoint)  # a corrupt one fails here, with its one-line error, not in a worker
        require_matching_features(meta, open_prepared(prepared_dir)[0], checkpoint)
    scenarios = scenarios_of(prepared_dir, start_offsets, max_scenarios)
    if not scenarios:
        raise PovlInputError(f"{prepared_dir}: the test recordings have no vehicle merging from an acceleration lane")
    workers = max(1, min(workers or os.cpu_count() or 1, len(scenarios)))
    manifest, recordings = open_prepared(prepared_dir)
    cv_sigma = cv_error_scale(recordings, FeatureConfig.from_json(manifest["config"]))  # once, not per worker
    init = (str(prepared_dir), str(checkpoint) if checkpoint else None, params, cv_sigma)
    results: list[dict[str, Any]] = []
    progress = tqdm(total=len(scenarios), desc="plan", unit="scenario")
    if workers == 1:
        _init_worker(*init)
        for scenario in scenarios:
            results += _run_scenario(scenario)
            progress.update()
    else:
        # one BLAS/OpenMP thread per worker: the solver's linear algebra otherwise spins a second
        # thread in every process, and two workers on two cores run at half speed
        for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(name, "1")
        context = multiprocessing.get_context("spawn")  # fresh processes read those variables at start
        with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker, initargs=init) as pool:
            for chunk in pool.map(_run_scenario, scenarios, chunksize=4):
                results += chunk
                progress.update()
    progress.close()
    steps, outcomes = step_table(results), scenario_table(results)
    names = list(dict.fromkeys(r["forecaster"] for r in results))
    metrics = {
        "scenarios": len(scenarios),
        "start_offsets_steps": list(start_offsets),
        "distance_bins_m": list(DISTANCE_BINS_M),
        "forecasters": names,
        "table_ii": table_ii(steps, names),
        "summary": summary_table(steps, outcomes, names),
        "merges_by_density": merge_table(outcomes, names),
        "params": asdict(params),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_dir / "steps.csv") as tmp:
        steps.to_csv(tmp, index=False)
    with atomic_path(out_dir / "scenarios.csv") as tmp:
        outcomes.to_csv(tmp, index=False)
    write_json_atomic(out_dir / "metrics.json", metrics)
    write_text_atomic(out_dir / "table.md", markdown_tables(metrics))
    from povl.plan.figures import plot_study_figures

    plot_study_figures(prepared_dir, checkpoint, scenarios, outcomes, out_dir / "figures", params, cv_sigma)
    return metrics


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
            "at_fault": r["at_fault"], "off_road": r["off_road"],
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
        })
    return pd.DataFrame(rows)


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
    """Mean iTTC, |jerk| and |F_u| over the steps whose clearance is below each bin, per forecaster.

    Row ``"all"`` averages every step. ``improvement_%`` is ``(CV - POVL) / CV`` (positive: POVL lower).
    """
    rows = []
    for bound in (*DISTANCE_BINS_M, np.inf):
        inside = steps[steps["clearance_m"] < bound]
        row: dict[str, Any] = {"clearance_below_m": "all" if np.isinf(bound) else bound}
        for key, _ in METRICS:
            means = inside.groupby("forecaster")[key].mean()
            counts = inside.groupby("forecaster")[key].count()
            for name in names:
                row[f"{key}_{name}"] = float(means.get(name, np.nan))
                row[f"steps_{name}"] = int(counts.get(name, 0))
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


def markdown_tables(metrics: dict[str, Any]) -> str:
    """Table II (one column group per metric) and the outcome summary, as Markdown."""
    names = metrics["forecasters"]
    has_gain = "CV" in names and "POVL" in names
    head = ["clearance <"]
    for _, label in METRICS:
        head += [f"{label} {n}" for n in names] + (["(CV−POVL)/CV"] if has_gain else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in metrics["table_ii"]:
        bound = row["clearance_below_m"]
        cells = ["all" if bound == "all" else f"{bound:g} m"]
        for key, _ in METRICS:
            cells += [_fmt(row[f"{key}_{n}"]) for n in names]
            if has_gain:
                gain = row[f"{key}_improvement_%"]
                cells.append("–" if not np.isfinite(gain) else f"{gain:+.1f} %")
        lines.append("| " + " | ".join(cells) + " |")
    steps_line = ", ".join(f"{n} {metrics['table_ii'][-1][f'steps_{n}']}" for n in names)
    out = ["Averages over the closed-loop steps whose clearance (bounding-box gap to the nearest vehicle) is "
           "below the bound: iTTC (largest over vehicles within 50 m), |longitudinal jerk|, |F_u|. "
           f"Steps per forecaster in total: {steps_line}.", "", *lines, ""]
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

