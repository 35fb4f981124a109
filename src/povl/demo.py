"""``povl demo``: the whole study in one command, resumable stage by stage, with a report.

Stages: simulate (the default benchmark, cached) -> prepare (cached; the train and val recordings a
second time with the committed recipe's tracking-noise augmentation, which training learns and
calibrates on) -> train (the ``small`` preset on a demo budget, or a matching checkpoint reused) ->
evaluate (on the test recordings as they are) -> plan (replay world) -> plan-sumo (a short study
among SUMO's reacting drivers) -> view -> report. Every stage writes its outputs atomically and,
when it is complete, a marker ``stages/<name>.json`` holding the hash of everything it depends on.
A rerun skips a stage whose marker matches and whose outputs exist, resumes an interrupted training
from its last checkpoint, and redoes any other interrupted stage; nothing half-written is ever
taken for a result.

Run folder::

    stages/*.json        one marker per completed stage (key, seconds, summary)
    train/               best/ and last/ checkpoints, log.csv (unless a checkpoint is reused)
    evaluation/          prediction table, metrics, figures (povl evaluate)
    planning/            Table II, outcomes, figures (povl plan)
    planning-sumo/       the same in the SUMO world (povl plan --world sumo), or a note why it could not run
    views/               a povl view page of the first test recording: forecasts and planning scenarios
    report.md, report.html
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import click

from povl.atomic import config_hash, write_json_atomic
from povl.defaults import DEFAULT_DATA_DIR, DEFAULT_PREPARED_DIR, DEFAULT_TRAIN_NOISE_M
from povl.errors import PovlInputError

DEMO_VERSION = 1  # bump when a stage's outputs change for the same configuration
VIEW_LOGS = 3  # planning scenarios per study shown in the demo's view


@dataclass(frozen=True)
class DemoConfig:
    """What the demo runs.

    Attributes:
        out: the run folder.
        data: an exiD-format dataset to use instead of simulating the default benchmark.
        splits: a splits file (YAML ``train/val/test: [ids]``) for ``data``.
        prepared: where the prepared samples go (default: ``povl_data/prepared`` for the default
            benchmark, ``<out>/prepared`` for other data); evaluation, planning and the view read them.
        train_noise: ``(min, max)`` [m] of the tracking-noise augmentation of the train and val
            recordings (``povl prepare --train-noise``), prepared beside ``prepared`` with the suffix
            ``-train-noise``; ``None``: training reads the recordings as they are.
        preset: model and training preset.
        iterations: training steps (the demo budget).
        val_every: validation (and checkpoint) interval [steps].
        reuse_checkpoint: a checkpoint used instead of training when it was trained with this preset
            on exactly these prepared recordings.
        eval_samples: seeded test samples of the prediction evaluation.
        plan_scenarios: planning scenarios (merge-containing, spread evenly over all of them).
        reactive_scenarios: scenarios of the SUMO-world study (0: none); it runs on recordings this
            project generated only (their simulation is re-run), and is skipped, with a note, for others.
        workers: processes for simulation, preparation and planning (default: cores).
        seed: seed of training and evaluation.
    """

    out: Path = Path("runs") / "demo"
    data: Path | None = None
    splits: Path | None = None
    prepared: Path | None = None
    train_noise: tuple[float, float] | None = DEFAULT_TRAIN_NOISE_M
    preset: str = "small"
    iterations: int = 1500
    val_every: int = 250
    reuse_checkpoint: Path | None = None
    eval_samples: int = 50_000
    plan_scenarios: int = 32
    reactive_scenarios: int = 12
    workers: int | None = None
    seed: int = 0

    @property
    def prepared_dir(self) -> Path:
        if self.prepared is not None:
            return self.prepared
        return DEFAULT_PREPARED_DIR if self.data is None else self.out / "prepared"

    @property
    def training_dir(self) -> Path:
        """The prepared samples training reads: ``prepared_dir``, or its augmented twin."""
        if self.train_noise is None:
            return self.prepared_dir
        return self.prepared_dir.with_name(self.prepared_dir.name + "-train-noise")


def _marker(out: Path, name: str) -> Path:
    return out / "stages" / f"{name}.json"


def _stage(out: Path, name: str, key: Any, outputs: list[Path], fn: Callable[[], dict[str, Any]],
           log: list[dict[str, Any]]) -> dict[str, Any]:
    """Run ``fn`` unless a marker with the same key exists and every output is there."""
    digest = config_hash({"stage": name, "version": DEMO_VERSION, "key": key})
    marker = _marker(out, name)
    if marker.is_file():
        try:
            done = json.loads(marker.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            done = {}
        if done.get("key") == digest and all(p.exists() for p in outputs):
            click.echo(f"[demo] {name}: done before ({done['seconds']:.1f} s then), reused", err=True)
            log.append({"stage": name, "status": "reused", "seconds": done["seconds"], **done["summary"]})
            return done["summary"]
    marker.unlink(missing_ok=True)
    click.echo(f"[demo] {name} ...", err=True)
    start = time.perf_counter()
    summary = fn()
    seconds = time.perf_counter() - start
    write_json_atomic(marker, {"key": digest, "seconds": seconds, "summary": summary})
    click.echo(f"[demo] {name}: {seconds:.1f} s", err=True)
    log.append({"stage": name, "status": "ran", "seconds": seconds, **summary})
    return summary


def _checkpoint_matches(checkpoint: Path, manifest: dict[str, Any], preset: str) -> bool:
    """Whether ``checkpoint`` was trained with ``preset`` (variable lengths) on exactly these recordings."""
    from povl.models.config import MODEL_PRESETS

    try:
        meta = json.loads((checkpoint / "config.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return False
    keys = {str(r["recording_id"]): r["key"] for r in manifest["recordings"]}
    return (meta.get("data_config_hash") == manifest["config_hash"] and meta.get("data_recordings") == keys
            and meta.get("model") == MODEL_PRESETS[preset].to_json()
            and not meta.get("train", {}).get("fixed_length", False))


def run_demo(config: DemoConfig) -> dict[str, Any]:
    """Run (or resume) every stage; return the stage log and the report's path."""
    from povl.data.tracking_noise import check_noise_range
    from povl.features import prepare
    from povl.models.config import MODEL_PRESETS, TRAIN_PRESETS

    if config.preset not in MODEL_PRESETS:
        raise PovlInputError(f"unknown preset {config.preset!r} (choose from {', '.join(MODEL_PRESETS)})")
    if config.train_noise is not None:  # before the simulation, not after it
        check_noise_range(config.train_noise)
    out = config.out
    out.mkdir(parents=True, exist_ok=True)
    log: list[dict[str, Any]] = []

    # simulate and prepare keep their own content-hash caches; they always run and report whether cached
    start = time.perf_counter()
    if config.data is None:
        from povl.sim.benchmark import generate_benchmark

        sim_manifest, cached = generate_benchmark(DEFAULT_DATA_DIR, workers=config.workers)
        data_dir = DEFAULT_DATA_DIR
        log.append({"stage": "simulate", "status": "cached" if cached else "ran",
                    "seconds": time.perf_counter() - start, "recordings": len(sim_manifest["recordings"])})
    else:
        if not config.data.is_dir():
            raise PovlInputError(f"{config.data}: no such dataset folder")
        data_dir = config.data
        log.append({"stage": "simulate", "status": "skipped (given data)", "seconds": 0.0})
    start = time.perf_counter()
    manifest, cached = prepare(data_dir, config.prepared_dir, splits_file=config.splits, workers=config.workers)
    training_manifest = manifest
    if config.train_noise is not None:
        training_manifest, noise_cached = prepare(data_dir, config.training_dir, splits_file=config.splits,
                                                  workers=config.workers, train_noise_m=config.train_noise)
        cached = cached and noise_cached
    log.append({"stage": "prepare", "status": "cached" if cached else "ran", "seconds": time.perf_counter() - start,
                "samples": sum(t["samples"] for t in manifest["totals"].values())})
    data_key, evaluated_key = (
        {"config_hash": m["config_hash"], "recordings": {str(r["recording_id"]): [r["key"], r["split"]]
                                                          for r in m["recordings"]}}
        for m in (training_manifest, manifest))

    model_config = MODEL_PRESETS[config.preset]
    train_config = replace(TRAIN_PRESETS[config.preset], max_iterations=config.iterations,
                           val_every=min(config.val_every, config.iterations), seed=config.seed)
    reuse = config.reuse_checkpoint
    if reuse is not None and not _checkpoint_matches(reuse, training_manifest, config.preset):
        click.echo(f"[demo] {reuse} was not trained with preset {config.preset} on these recordings: training",
                   err=True)
        reuse = None
    train_dir = out / "train"
    checkpoint = reuse if reuse is not None else train_dir / "best"
    train_key = {"data": data_key, "model": model_config.to_json(), "train": train_config.to_json(),
                 "reuse": str(reuse) if reuse is not None else None}

    def do_train() -> dict[str, Any]:
        if reuse is not None:
            return {"checkpoint": str(reuse), "reused_checkpoint": True}
        from povl.train import train

        key_file = train_dir / "demo_key.json"
        digest = config_hash(train_key)
        if train_dir.exists() and (not key_file.is_file() or json.loads(key_file.read_text())["key"] != digest):
            shutil.rmtree(train_dir)  # a run of another configuration: never resume from it
        train_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(key_file, {"key": digest})
        result = train(config.training_dir, train_dir, model_config, train_config, resume=True)
        return {"checkpoint": str(checkpoint), "iterations": result.iterations,
                "best_val_rmse_m": round(result.best_val_rmse, 4)}

    _stage(out, "train", train_key, [checkpoint / "config.json"], do_train, log)

    evaluation = out / "evaluation"
    eval_key = {"train": train_key, "data": evaluated_key, "samples": config.eval_samples, "seed": config.seed}

    def do_evaluate() -> dict[str, Any]:
        from povl.eval import evaluate

        results = evaluate(config.prepared_dir, evaluation, {"POVL": checkpoint}, max_samples=config.eval_samples,
                           seed=config.seed)
        return {"samples": results["samples"]}

    _stage(out, "evaluate", eval_key, [evaluation / "table.md", evaluation / "metrics.json"], do_evaluate, log)

    planning = out / "planning"
    from povl.plan.mpc import PLANNER_VERSION
    from povl.study.config import StudyConfig

    study = StudyConfig(config.prepared_dir, checkpoint, max_scenarios=config.plan_scenarios, log_steps=True)
    # the planner's settings and version are in the key: a changed planner replans
    plan_key = {"train": train_key, "data": evaluated_key, "scenarios": config.plan_scenarios, "kind": "merge",
                "planner": PLANNER_VERSION, "params": asdict(study.params)}

    def do_plan() -> dict[str, Any]:
        from povl.study.runner import run

        return {"scenarios": run(study, planning, config.workers)["scenarios"]}

    _stage(out, "plan", plan_key, [planning / "table.md", planning / "metrics.json"], do_plan, log)

    reactive = out / "planning-sumo"
    reactive_key = {**plan_key, "scenarios": config.reactive_scenarios, "world": "sumo"}

    def do_plan_sumo() -> dict[str, Any]:
        from povl.atomic import write_text_atomic
        from povl.study.runner import run

        try:
            metrics = run(replace(study, max_scenarios=config.reactive_scenarios, world="sumo"), reactive,
                          config.workers)
        except PovlInputError as error:  # data the co-simulation cannot rebuild (real recordings): said so
            write_text_atomic(reactive / "table.md", f"The SUMO world could not run on this data: {error}\n")
            return {"scenarios": 0, "skipped": str(error)}
        return {"scenarios": metrics["scenarios"]}

    if config.reactive_scenarios > 0:
        _stage(out, "plan-sumo", reactive_key, [reactive / "table.md"], do_plan_sumo, log)

    views = out / "views"
    view_key = {"plan": plan_key, "reactive": reactive_key if config.reactive_scenarios > 0 else None,
                "logs": VIEW_LOGS}

    def do_view() -> dict[str, Any]:
        return {"views": write_demo_views(config.prepared_dir, checkpoint, [planning, reactive], views)}

    _stage(out, "view", view_key, [views / "index.json"], do_view, log)

    from povl.report import write_report

    report = write_report(out, log, config_summary(config))
    write_json_atomic(out / "timings.json", {"stages": log, "total_seconds": sum(s["seconds"] for s in log
                                                                                 if s["status"] != "reused")})
    return {"stages": log, "report": str(report)}


def write_demo_views(prepared_dir: Path, checkpoint: Path, studies: list[Path], views: Path) -> list[str]:
    """One viewer page (:mod:`povl.view`) of the first test recording: the model's forecasts of it
    (``povl predict``) and the step logs of up to ``VIEW_LOGS`` of its planning scenarios per study.
    Returns the pages' paths relative to the run folder (also in ``views/index.json``)."""
    from povl.features import open_prepared
    from povl.online.forecast import predict_recording
    from povl.view import build_view

    manifest, _ = open_prepared(prepared_dir)
    test = [r for r in manifest["recordings"] if r["split"] == "test"]
    if not test:
        write_json_atomic(views / "index.json", {"views": []})
        return []
    record = test[0]
    views.mkdir(parents=True, exist_ok=True)
    forecasts = views / f"forecasts_{record['recording_id']:02d}.parquet"
    predict_recording(Path(record["tracks_file"]), checkpoint, forecasts)
    logs = [log for study in studies
            for log in sorted((study / "log").glob(f"r{record['recording_id']}_*.npz"))[:VIEW_LOGS]]
    page = views / f"recording_{record['recording_id']:02d}.html"
    build_view(Path(record["tracks_file"]), page, [forecasts], logs)
    pages = [str(page.relative_to(views.parent))]
    write_json_atomic(views / "index.json", {"views": pages})
    return pages


def config_summary(config: DemoConfig) -> dict[str, Any]:
    """The configuration as plain JSON values (for the report)."""
    return {k: (str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v)
            for k, v in asdict(config).items()}
