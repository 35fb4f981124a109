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
    study.json      the settings (:class:`~povl.study.config.StudyConfig`)
    figures/        plan_scenario.png, plan_controls.png, potential_field.png, and the log they were
                    drawn from (r<rec>_k<road>_t<track>_s<start>.npz, :mod:`povl.closed_loop.log_archive`)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from povl.atomic import atomic_path, write_json_atomic, write_text_atomic
from povl.closed_loop.forecaster_set import cv_error_scale, forecast_predictors, make_forecasters
from povl.closed_loop.forecasters import ModelForecaster
from povl.closed_loop.forked_runs import run_forecasters
from povl.closed_loop.idm_world import IdmWorld, TrackTable
from povl.closed_loop.margins import MarginTable, fit_margin_tables
from povl.closed_loop.matched_noise import error_profile
from povl.closed_loop.recency import recently_observed
from povl.closed_loop.scenario_log import log_name
from povl.closed_loop.scenario_runner import ClosedLoop, ClosedLoopParams
from povl.closed_loop.scenarios import (
    RecordingScene,
    Scenario,
    find_merge_scenarios,
    find_scenarios,
    load_scene,
    road_keys,
)
from povl.closed_loop.sumo_world import SumoWorld, recording_spec
from povl.closed_loop.world import ReplayWorld, World
from povl.errors import PovlInputError
from povl.executor import Executor, ordered_map
from povl.features import FeatureConfig, open_prepared
from povl.features.split_samples import SplitSamples
from povl.study.comparisons import outcome_table, paired_table, self_check_table, sensitivity_table
from povl.study.config import StudyConfig
from povl.study.markdown import markdown_tables
from povl.study.store import ResultStore
from povl.study.summaries import (
    DISTANCE_BINS_M,
    merge_table,
    scenario_table,
    step_table,
    summarise_trace,
    summary_table,
    table_ii,
)

_WORKER: dict[str, Any] = {}


@dataclass(frozen=True)
class ForecastCalibration:
    """What the forecasters are calibrated with, fitted once by the study and handed to its workers.

    Attributes:
        cv_sigma: ``(H, 2)`` CV's per-step error scale on the train split [m] (``None``: no train split).
        margins: each model forecaster's margin table on the validation split (calibrated margins only).
        profiles: error profiles ``(H, 2)`` [m] on the validation split of the forecasters GT is matched
            to in the self-check (POVL first, then CV; self-check only).
    """

    cv_sigma: NDArray[np.float64] | None
    margins: dict[str, MarginTable] | None = None
    profiles: dict[str, NDArray[np.float64]] | None = None


def forecast_calibration(config: StudyConfig) -> ForecastCalibration:
    """CV's error scale and, where ``config`` asks for them, the margin tables and error profiles."""
    manifest, recordings = open_prepared(config.prepared_dir)
    features = FeatureConfig.from_json(manifest["config"])
    cv_sigma = cv_error_scale(recordings, features)
    if config.margins != "calibrated" and not config.self_check:
        return ForecastCalibration(cv_sigma)
    cv, predictors = forecast_predictors(config.checkpoint, features, cv_sigma, config.fixed_checkpoint,
                                         config.modes_checkpoint)
    val = SplitSamples([r for r in recordings if r.split == "val"], features)
    if len(val) == 0:
        raise PovlInputError(f"{config.prepared_dir}: calibrated margins and the self-check need a validation split")
    margins = fit_margin_tables(predictors, val, features) if config.margins == "calibrated" else None
    profiles = None
    if config.self_check:
        like = [p for p in predictors if p.name == "POVL"] + [cv]
        profiles = {p.name: error_profile(p, val) for p in like}
    return ForecastCalibration(cv_sigma, margins, profiles)  # type: ignore[arg-type]


# the paired comparisons, where both ran (the K-mode model: against POVL, and its planners against each other)
PAIRS = (("CV", "POVL"), ("CV", "FL"), ("FL", "POVL"), ("POVL", "POVL-K"), ("POVL-K", "POVL-KC"), ("CV", "POVL-KC"),
         ("POVL", "POVL-KC"))


def _init_worker(config: StudyConfig, calibration: ForecastCalibration, log_dir: str | None) -> None:
    from povl.threads import configure_threads

    configure_threads(1)  # one worker per core: one PyTorch and one OpenBLAS thread
    manifest, recordings = open_prepared(config.prepared_dir)
    features = FeatureConfig.from_json(manifest["config"])
    loop = ClosedLoop(config.params, features)
    if config.modes_checkpoint is not None:
        # built here, once: the SUMO world runs each scenario in a fork of this process, which would
        # otherwise build it again in the first contingency step of every scenario
        loop.merge_planner.prepare_contingency()
    forecasters = make_forecasters(config.checkpoint, features, calibration.cv_sigma, config.fixed_checkpoint,
                                   config.noise_levels, ground_truth=config.world == "replay",
                                   margins=calibration.margins, matched=calibration.profiles,
                                   modes_checkpoint=config.modes_checkpoint)
    for forecaster in forecasters:  # here, once, and not in every forked run's first step
        if isinstance(forecaster, ModelForecaster):
            forecaster.warm_up()
    _WORKER.update(
        records={r["recording_id"]: r for r in manifest["recordings"]},
        prepared={r.recording_id: r for r in recordings},
        dt=1.0 / features.sample_rate_hz,
        forecasters=forecasters,
        loop=loop,
        log_dir=Path(log_dir) if log_dir else None,
        scenes={},
        world=config.world,
        worlds={},
        tables={},
    )


def _scene(recording_id: int, road_key: int) -> RecordingScene:
    scenes: dict[tuple[int, int], RecordingScene] = _WORKER["scenes"]
    if (recording_id, road_key) not in scenes:
        scenes.clear()  # scenarios arrive grouped by recording and carriageway: keep one in memory
        scenes[recording_id, road_key] = load_scene(_WORKER["prepared"][recording_id],
                                                    _WORKER["records"][recording_id], _WORKER["dt"], road_key)
    return scenes[recording_id, road_key]


def _world(scene: RecordingScene, scenario: Scenario) -> World:
    """The worker's world for ``scenario``: the replay of ``scene``, its IDM world (the track table kept
    per recording), or its recording's SUMO co-simulation (one at a time: libsumo runs one simulation
    per process)."""
    if _WORKER["world"] == "replay":
        return ReplayWorld(scene)
    vehicle = _WORKER["loop"].params.mpc.vehicle
    if _WORKER["world"] == "idm":
        tables: dict[tuple[int, int], TrackTable] = _WORKER["tables"]
        key = (scenario.recording_id, scenario.road_key)
        if key not in tables:
            tables.clear()
            tables[key] = TrackTable.of_scene(scene)
        return IdmWorld(scene, (vehicle.length, vehicle.width), table=tables[key])
    worlds: dict[tuple[int, int], World] = _WORKER["worlds"]
    key = (scenario.recording_id, scenario.road_key)
    if key not in worlds:
        _close_worlds()
        worlds[key] = SumoWorld.of_record(scene, _WORKER["records"][scenario.recording_id],
                                          (vehicle.length, vehicle.width))
    return worlds[key]


def _close_worlds() -> None:
    for opened in _WORKER["worlds"].values():
        opened.close()
    _WORKER["worlds"].clear()


def _run_scenario(scenario: Scenario) -> list[dict[str, Any]]:
    scene = _scene(scenario.recording_id, scenario.road_key)
    loop: ClosedLoop = _WORKER["loop"]
    log_dir: Path | None = _WORKER.get("log_dir")
    world = _world(scene, scenario)
    traces = run_forecasters(loop, scene, scenario, _WORKER["forecasters"], world, record=log_dir is not None)
    if log_dir is not None:
        from povl.closed_loop.log_archive import write_log

        vehicle = loop.params.mpc.vehicle
        write_log(log_dir, scene, scenario, traces, (vehicle.length, vehicle.width))
    recent = recently_observed(loop, scene, scenario)
    return [summarise_trace(trace, _WORKER["dt"], loop.params.ttc_horizon_s, recent) for trace in traces]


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


def recently_observed_scenarios(config: StudyConfig, scenarios: Sequence[Scenario]) -> list[Scenario]:
    """The recently observed ones among ``scenarios`` with ``config``'s perception, in their order
    (:func:`~povl.closed_loop.recency.recently_observed`: a replay of the recording, no forecaster)."""
    manifest, recordings = open_prepared(config.prepared_dir)
    features = FeatureConfig.from_json(manifest["config"])
    records = {r["recording_id"]: r for r in manifest["recordings"]}
    prepared = {r.recording_id: r for r in recordings}
    loop = ClosedLoop(config.params, features)
    scenes: dict[tuple[int, int], RecordingScene] = {}
    kept = []
    for scenario in scenarios:
        key = (scenario.recording_id, scenario.road_key)
        if key not in scenes:
            scenes.clear()  # scenarios come grouped by recording and carriageway
            scenes[key] = load_scene(prepared[scenario.recording_id], records[scenario.recording_id],
                                     1.0 / features.sample_rate_hz, scenario.road_key)
        if recently_observed(loop, scenes[key], scenario):
            kept.append(scenario)
    return kept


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
    """:func:`run` with a :class:`~povl.study.config.StudyConfig` of these settings."""
    config = StudyConfig(
        Path(prepared_dir), None if checkpoint is None else Path(checkpoint),
        None if fixed_checkpoint is None else Path(fixed_checkpoint),
        None if start_offsets is None else tuple(start_offsets), max_scenarios, tuple(noise_levels), world,
        log_steps, figures, params or ClosedLoopParams(),
    )
    return run(config, Path(out_dir), workers)


def run(config: StudyConfig, out_dir: Path, workers: int | None = None, executor: Executor | None = None
        ) -> dict[str, Any]:
    """Run every scenario with every forecaster on ``workers`` processes (default: cores), or on
    ``executor`` (:mod:`povl.executor`: the local pool or Ray; the same results); write tables and
    figures to ``out_dir`` and the settings to ``out_dir/study.json``.

    In the ``sumo`` world SUMO's drivers react to the EV (:mod:`povl.closed_loop.sumo_world`), in the
    ``idm`` world the recorded vehicles brake for it (:mod:`povl.closed_loop.idm_world`); there is no
    ground truth in either, so no GT forecasters. Each scenario's results are written to
    ``out_dir/scenarios/`` as it finishes, so an interrupted study resumes where it stopped (with the
    same settings). With ``log_steps`` every scenario's per-step log goes to ``out_dir/log/``
    (:mod:`povl.closed_loop.log_archive`).
    """
    manifest, _ = open_prepared(config.prepared_dir)
    config.check_checkpoints(manifest)
    scenarios = scenarios_of(config.prepared_dir, config.start_offsets, config.max_scenarios)
    if not scenarios:
        raise PovlInputError(f"{config.prepared_dir}: the test recordings have no vehicle merging from an "
                             "acceleration lane")
    if config.recently_observed_only:
        scenarios = recently_observed_scenarios(config, scenarios)
        if not scenarios:
            raise PovlInputError(f"{config.prepared_dir}: none of the scenarios is recently observed with "
                                 f"this perception (range {config.params.perception_range:g} m)")
    if config.world == "sumo":  # a recording the co-simulation cannot rebuild fails here, in one line
        records = {r["recording_id"]: r for r in manifest["recordings"]}
        for recording_id in sorted({s.recording_id for s in scenarios}):
            recording_spec(records[recording_id])
    calibration = forecast_calibration(config)  # once, not per worker
    init = (config, calibration, str(out_dir / "log") if config.log_steps else None)
    store = ResultStore(out_dir / "scenarios", config.store_settings(manifest))
    results_by: dict[Scenario, list[dict[str, Any]] | None] = {s: store.load(s) for s in scenarios}
    logged = (lambda s: (out_dir / "log" / log_name(s)).is_file()) if config.log_steps else (lambda s: True)
    todo = [s for s, r in results_by.items() if r is None or not logged(s)]
    executor = executor or Executor(workers=workers)
    progress = tqdm(total=len(scenarios), initial=len(scenarios) - len(todo), desc="plan", unit="scenario")
    # the workers start fresh (spawn): libsumo and the solver's threads do not survive a fork
    for scenario, chunk in zip(todo, ordered_map(_run_scenario, todo, executor, _init_worker, init, spawn=True),
                               strict=True):
        results_by[scenario] = store.save(scenario, chunk)
        progress.update()
    if todo and executor.kind == "local" and executor.worker_count(len(todo)) == 1:
        _close_worlds()  # the scenarios ran in this process
    progress.close()
    results = [r for s in scenarios for r in results_by[s]]  # type: ignore[union-attr]
    steps, outcomes = step_table(results), scenario_table(results)
    names = list(dict.fromkeys(r["forecaster"] for r in results))
    metrics = {
        "scenarios": len(scenarios),
        "world": config.world,
        "scenario_kind": config.scenario_kind,
        "start_offsets_steps": None if config.start_offsets is None else list(config.start_offsets),
        "distance_bins_m": list(DISTANCE_BINS_M),
        "forecasters": names,
        "table_ii": table_ii(steps, names),
        "table_ii_paper": table_ii(steps, names, paper_protocol=True),
        "summary": summary_table(steps, outcomes, names),
        "closed_loop": outcome_table(outcomes, steps, names),
        "paired": {f"{first}-{second}": paired_table(outcomes, first, second)
                   for first, second in PAIRS if {first, second} <= set(names)},
        "merges_by_density": merge_table(outcomes, names),
        "params": asdict(config.params),
        "margins": config.margins,
        **({"margin_quantiles": {name: {"coverage": table.coverage, "samples": table.samples,
                                        "quantile_at_5s": table.quantile[:, -1].tolist()}
                                 for name, table in calibration.margins.items()}} if calibration.margins else {}),
    }
    if config.noise_levels:
        metrics["sensitivity"] = sensitivity_table(outcomes, ["GT", *(f"GT+{v:g}m" for v in config.noise_levels),
                                                              "CV"])
    if calibration.profiles:
        order = ["GT", *(f"GT~{name}" for name in calibration.profiles)]
        metrics["self_check"] = {**self_check_table(outcomes, order),
                                 "error_profiles_at_5s_m": {name: profile[-1].tolist()
                                                            for name, profile in calibration.profiles.items()}}
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_dir / "steps.csv") as tmp:
        steps.to_csv(tmp, index=False)
    with atomic_path(out_dir / "scenarios.csv") as tmp:
        outcomes.to_csv(tmp, index=False)
    write_json_atomic(out_dir / "metrics.json", metrics)
    write_json_atomic(out_dir / "study.json", config.to_json())
    write_text_atomic(out_dir / "table.md", markdown_tables(metrics))
    if config.figures:
        from povl.study.scenario_figures import pick_scenario, plot_study_figures

        scenario = pick_scenario(scenarios, outcomes)
        scene, traces = figure_traces(config, scenario, calibration)
        plot_study_figures(scene, scenario, traces, out_dir / "figures", config.params)
        from povl.closed_loop.log_archive import write_log

        vehicle = config.params.mpc.vehicle  # the log the figures were drawn from, --log-steps or not
        write_log(out_dir / "figures", scene, scenario, list(traces.values()), (vehicle.length, vehicle.width))
    return metrics


def figure_traces(config: StudyConfig, scenario: Scenario, calibration: ForecastCalibration
                  ) -> tuple[RecordingScene, dict[str, Any]]:
    """The scene of ``scenario`` and its recorded traces (plans, forecasts, perceived vehicles) with GT
    (replay only), CV and POVL, for the figures: the scenario is run again with them, in ``config.world``
    (runs are deterministic, so these are the study's own; keeping every scenario's full-precision log
    until the figure's scenario is known would cost megabytes per scenario)."""
    _init_worker(StudyConfig(config.prepared_dir, config.checkpoint, world=config.world, params=config.params,
                             margins=config.margins), replace(calibration, profiles=None), None)
    scene = _scene(scenario.recording_id, scenario.road_key)
    try:
        world = _world(scene, scenario)
        loop: ClosedLoop = _WORKER["loop"]
        traces = {f.name: loop.run(scene, scenario, f, record=True, world=world) for f in _WORKER["forecasters"]}
    finally:
        _close_worlds()
    return scene, traces
