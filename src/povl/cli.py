"""The ``povl`` command line."""

from __future__ import annotations

import atexit
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import click

from povl import __version__
from povl.defaults import (
    DEFAULT_CHECKPOINT,
    DEFAULT_DATA_DIR,
    DEFAULT_PREPARED_DIR,
    DEFAULT_TRAIN_NOISE_M,
    DEFAULT_WIDE_DATA_DIR,
)
from povl.errors import PovlInputError, SimulationError
from povl.sim.sites import ALL_SITES


def _table(rows: Sequence[dict[str, Any]]) -> str:
    """A plain-text table of ``rows`` (all with the same keys)."""
    if not rows:
        return "(empty)"
    keys = list(rows[0])
    cells = [[str(r[k]) for k in keys] for r in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    line = "  ".join(k.ljust(w) for k, w in zip(keys, widths, strict=True))
    body = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join([line, "  ".join("-" * w for w in widths), *body])


def executor_options(command: Any) -> Any:
    """``--executor`` and ``--ray-address`` (:mod:`povl.executor`) on a command with ``--workers``."""
    command = click.option("--ray-address", default=None, metavar="ADDRESS",
                           help="With --executor ray: the cluster to use (auto, or ray://HEAD:10001); "
                                "default: start a local Ray instance.")(command)
    return click.option("--executor", "executor_kind", type=click.Choice(["local", "ray"]), default="local",
                        show_default=True,
                        help="Run the jobs in a local process pool or on Ray (the same results).")(command)


def threads_option(command: Any) -> Any:
    """``--threads`` (:mod:`povl.threads`) on a command that computes with PyTorch."""
    return click.option("--threads", type=click.IntRange(min=1), default=None,
                        help="PyTorch threads (default: POVL_THREADS, OMP_NUM_THREADS, else the cores not busy "
                             "with other work when the command starts).")(command)


def _use_threads(threads: int | None) -> None:
    from povl.threads import configure_threads

    configure_threads(threads)


def _executor(kind: str, workers: int | None, address: str | None) -> Any:
    from povl.executor import Executor

    return Executor(kind, workers, address)


@click.group()
@click.version_option(__version__, prog_name="povl")
def cli() -> None:
    """povl: trajectory prediction from variable-length observations and MPC highway merging."""


@cli.command()
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=DEFAULT_DATA_DIR,
              show_default=True,
              help="Dataset folder (exiD layout: data/, maps/); with --extended: povl_data/benchmark-extended; "
                   f"with --wide: {DEFAULT_WIDE_DATA_DIR}.")
@click.option("--site", type=click.Choice(sorted(ALL_SITES)),
              default=None, help="Simulate one recording of this site instead of the default benchmark.")
@click.option("--extended", is_flag=True,
              help="Simulate the extended benchmark: the default one plus five recordings each of the "
                   "weaving and exit sites (25 recordings).")
@click.option("--wide", type=click.IntRange(min=1, max=60), default=None, metavar="N",
              help="Simulate the wide benchmark: N recordings (ids 21..20+N), each at its own on-ramp site "
                   "drawn from ranges, with drawn demand, mixed car-following models and tracking noise "
                   "(train/val only).")
@click.option("--plain-traffic", is_flag=True,
              help="With --wide: the same sites, demand and splits with SUMO's default Krauss drivers and exact "
                   "positions (the traffic-mix ablation; default folder: povl_data/benchmark-wide-plain).")
@click.option("--drivers", type=click.Choice(["krauss", "calibrated"]), default="krauss", show_default=True,
              help="Not with --wide: the benchmarks' three-class Krauss drivers, or the population calibrated to "
                   "real traffic (docs/driver-calibration.md; default folder: the benchmark's + '-calibrated').")
@click.option("--id-offset", type=click.IntRange(min=0, max=98), default=0, show_default=True,
              help="Not with --wide: add this to every recording id (the seeds stay), so that the recordings "
                   "can be prepared beside another benchmark's.")
@click.option("--seed-offset", type=click.IntRange(min=0), default=0, show_default=True,
              help="Not with --wide or --site: add this to every recording's SUMO seed: fresh recordings of the "
                   "same sites and demand (with --id-offset, test-only recordings no model was trained on).")
@click.option("--minutes", type=click.FloatRange(min=0.1, max=240), default=None,
              help="Recorded minutes per recording (default: benchmark 6, wide 5, single recording 10).")
@click.option("--main-flow", type=click.FloatRange(min=50, max=3000), default=1400.0, show_default=True,
              help="Single recording: main carriageway demand [veh/h/lane].")
@click.option("--ramp-flow", type=click.FloatRange(min=10, max=2500), default=700.0, show_default=True,
              help="Single recording: slip road demand [veh/h] (exit site: off-ramp demand).")
@click.option("--seed", type=int, default=1, show_default=True,
              help="Single recording: SUMO seed; --wide: seed of the drawn sites and traffic.")
@click.option("--recording-id", type=click.IntRange(min=0, max=99), default=1, show_default=True,
              help="Single recording: levelX recordingId.")
@click.option("--workers", type=click.IntRange(min=1), default=None, help="Parallel SUMO runs (default: cores).")
@executor_options
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def simulate(
    out_dir: Path, site: str | None, extended: bool, wide: int | None, minutes: float | None, main_flow: float,
    ramp_flow: float, seed: int, recording_id: int, workers: int | None, as_json: bool, plain_traffic: bool,
    drivers: str, id_offset: int, seed_offset: int, executor_kind: str, ray_address: str | None,
) -> None:
    """Simulate highway recordings with SUMO and write them in exiD format.

    With no options, generates the embedded default benchmark (three on-ramp sites, five
    recordings each, split by recording into train/val/test) and prints a summary; a second call
    is instant. --extended adds the weaving and exit sites; --site simulates one recording;
    --wide N simulates N recordings at drawn on-ramp sites (docs/wide-benchmark.md);
    --drivers calibrated drives any of the others with the calibrated driver population.
    """
    from dataclasses import replace

    from povl.sim import (
        RecordingSpec,
        TrafficSpec,
        default_recordings,
        extended_recordings,
        generate_benchmark,
        summarise,
    )
    from povl.sim.traffic import CALIBRATED_DRIVERS

    if extended and site is not None:
        raise click.UsageError("--extended and --site exclude each other")
    if wide is not None and (extended or site is not None):
        raise click.UsageError("--wide excludes --extended and --site")
    if plain_traffic and wide is None:
        raise click.UsageError("--plain-traffic needs --wide")
    if wide is not None and (drivers != "krauss" or id_offset):
        raise click.UsageError("--wide draws its own drivers and ids: --drivers and --id-offset are for the others")
    if seed_offset and (wide is not None or site is not None):
        raise click.UsageError("--seed-offset is for the benchmarks; --site takes --seed")
    executor = _executor(executor_kind, workers, ray_address)
    if wide is not None:
        _simulate_wide(out_dir, wide, seed, minutes, executor, as_json, plain_traffic)
        return
    if site is None:
        recordings = extended_recordings if extended else default_recordings
        specs = recordings() if minutes is None else recordings(minutes * 60.0)
        source = click.get_current_context().get_parameter_source("out_dir")
        if extended and source == click.core.ParameterSource.DEFAULT:
            out_dir = DEFAULT_DATA_DIR.with_name("benchmark-extended")
    else:
        traffic = TrafficSpec(main_flow=main_flow, ramp_flow=ramp_flow)
        specs = [RecordingSpec(recording_id, site, traffic, (minutes or 10.0) * 60.0, seed, split="test")]
    if max(s.recording_id for s in specs) + id_offset > 99:
        raise click.UsageError(f"--id-offset {id_offset}: recording ids must stay at most 99")
    calibrated = drivers == "calibrated"
    specs = [replace(s, recording_id=s.recording_id + id_offset, seed=s.seed + seed_offset,
                     traffic=replace(s.traffic, drivers=CALIBRATED_DRIVERS) if calibrated else s.traffic)
             for s in specs]
    if calibrated and click.get_current_context().get_parameter_source("out_dir") == click.core.ParameterSource.DEFAULT:
        out_dir = out_dir.with_name(out_dir.name + "-calibrated")
    manifest, cached = generate_benchmark(out_dir, specs, progress=not as_json, executor=executor)
    summary = summarise(manifest)
    if as_json:
        click.echo(json.dumps({"out": str(out_dir), "cached": cached, "locations": summary}, indent=2))
        return
    state = "cached" if cached else "generated"
    click.echo(f"{state}: {out_dir} ({len(manifest['recordings'])} recordings)")
    click.echo(_table([{k: "-" if v is None else v for k, v in row.items()} for row in summary]))


def _simulate_wide(out_dir: Path, n: int, seed: int, minutes: float | None, executor: Any, as_json: bool,
                   plain_traffic: bool = False) -> None:
    """``povl simulate --wide N``: generate (or reuse) the wide benchmark and print one row per recording."""
    from povl.sim import generate_benchmark
    from povl.sim.wide import DEFAULT_WIDE_DURATION_S, WideTraffic, wide_recordings, wide_summary

    if click.get_current_context().get_parameter_source("out_dir") == click.core.ParameterSource.DEFAULT:
        out_dir = DEFAULT_WIDE_DATA_DIR.with_name(DEFAULT_WIDE_DATA_DIR.name + "-plain") if plain_traffic \
            else DEFAULT_WIDE_DATA_DIR
    duration_s = DEFAULT_WIDE_DURATION_S if minutes is None else minutes * 60.0
    specs = wide_recordings(n, seed, duration_s, traffic=WideTraffic(mixed_traffic=not plain_traffic))
    manifest, cached = generate_benchmark(out_dir, specs, progress=not as_json, executor=executor)
    rows = wide_summary(manifest)
    if as_json:
        click.echo(json.dumps({"out": str(out_dir), "cached": cached, "recordings": rows}, indent=2))
        return
    click.echo(f"{'cached' if cached else 'generated'}: {out_dir} ({len(rows)} recordings, seed {seed})")
    click.echo(_table(rows))


@cli.command()
@click.option("--data", "data_dirs", type=click.Path(file_okay=False, path_type=Path), multiple=True,
              default=[DEFAULT_DATA_DIR], show_default=True,
              help="Dataset folder holding data/NN_tracks.csv (exiD or highD format); repeat to combine folders "
                   "(recording ids must differ).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=DEFAULT_PREPARED_DIR,
              show_default=True, help="Folder of the prepared samples (cache).")
@click.option("--splits", "splits_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="YAML {train: [ids], val: [ids], test: [ids]} (default: the benchmark's splits).")
@click.option("--perception-range", type=click.FloatRange(min=10, max=390), default=150.0, show_default=True,
              help="Surrounding vehicles beyond this [m] are ghosts.")
@click.option("--workers", type=click.IntRange(min=1), default=None, help="Parallel recordings (default: cores).")
@executor_options
@click.option("--train-noise", "train_noise", type=(click.FloatRange(min=0.0, max=1.0),
                                                    click.FloatRange(min=0.0, max=1.0)), default=None,
              metavar="MIN MAX",
              help="Add a tracking-like position error to every train and val recording (not to test "
                   "recordings), its sigma [m] drawn per recording from [MIN, MAX]: an augmentation, so that "
                   "no input the model learns or is calibrated on is simulator-exact.")
@click.option("--noise-test", is_flag=True,
              help="Perturb the test recordings too (their own draw from the --train-noise range): to evaluate "
                   "a model on tracker-like tracks, not for training.")
@click.option("--json", "as_json", is_flag=True, help="Print the totals as JSON.")
def prepare(
    data_dirs: tuple[Path, ...], out_dir: Path, splits_file: Path | None, perception_range: float,
    workers: int | None, train_noise: tuple[float, float] | None, noise_test: bool, as_json: bool,
    executor_kind: str, ray_address: str | None,
) -> None:
    """Turn recordings into cached samples: 38 features per step (the paper's 28 and 10 existence
    flags), 5 Hz, observations 2..15 steps.

    A second run with the same inputs and options is instant; a changed recording or option
    rebuilds what it affects.
    """
    from povl.features import FeatureConfig
    from povl.features import prepare as run_prepare

    for data_dir in data_dirs:
        if not data_dir.is_dir():
            raise PovlInputError(f"{data_dir}: no such dataset folder (run povl simulate first)")
    config = FeatureConfig(perception_range_m=perception_range)
    manifest, cached = run_prepare(list(data_dirs), out_dir, config, splits_file, progress=not as_json,
                                   train_noise_m=train_noise, noise_test=noise_test,
                                   executor=_executor(executor_kind, workers, ray_address))
    if as_json:
        click.echo(json.dumps({"out": str(out_dir), "cached": cached, "totals": manifest["totals"],
                               "off_road_rows": sum(r.get("off_road_rows", 0) for r in manifest["recordings"])},
                              indent=2))
        return
    click.echo(f"{'cached' if cached else 'prepared'}: {out_dir}")
    rows = [{"split": split, **counts} for split, counts in manifest["totals"].items()]
    click.echo(_table(rows))
    off_road = sum(r.get("off_road_rows", 0) for r in manifest["recordings"])
    click.echo(f"rows on no modelled carriageway or ramp, dropped: {off_road:,}")


@cli.command()
@click.option("--data", "prepared_dir", type=click.Path(file_okay=False, path_type=Path),
              default=DEFAULT_PREPARED_DIR, show_default=True, help="Prepared samples (povl prepare).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Run folder (default: runs/<preset>[-fixed15][-ar]).")
@click.option("--preset", type=click.Choice(["paper", "small", "tiny"]), default="small", show_default=True)
@click.option("--decoder", type=click.Choice(["one_pass", "autoregressive"]), default="one_pass", show_default=True)
@click.option("--fixed-length", is_flag=True, help="Train on 15-step observations only (the baseline).")
@click.option("--iterations", type=click.IntRange(min=1), default=None, help="Override the preset's budget.")
@click.option("--learning-rate", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="Override the preset's (peak) learning rate, e.g. lower for fine-tuning.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--schedule", type=click.Choice(["warmup_cosine", "constant"]), default=None,
              help="Learning-rate schedule (default: the preset's; paper: constant).")
@click.option("--prior", type=click.Choice(["cv", "none"]), default="cv", show_default=True,
              help="Mean = constant velocity + learned residual (cv), or the paper's whole displacement (none).")
@click.option("--no-flags", is_flag=True, help="Ablation: the paper's 28 features, ghosts at +-400 m, no flags.")
@click.option("--no-state-to-head", is_flag=True,
              help="Ablation: the current state reaches the head through attention only.")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last checkpoint.")
@click.option("--init-from", "init_from", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Fine-tune: start from this checkpoint's weights and architecture (the preset gives the "
                   "training settings only); its calibration and guard are fitted anew.")
@click.option("--refit-normalisation", is_flag=True,
              help="With --init-from: standardise with the new training split's statistics, not the checkpoint's.")
@click.option("--freeze-encoder", is_flag=True,
              help="With --init-from: train the decoder and head only.")
@click.option("--modes", type=click.IntRange(min=1, max=16), default=1, show_default=True,
              help="K whole-trajectory modes with probabilities (1: the unimodal model).")
@click.option("--mode-loss", type=click.Choice(["wta", "mixture"]), default="wta", show_default=True,
              help="With --modes > 1: winner takes all (the closest mode's NLL and probability) or the mixture's NLL.")
@threads_option
def train(
    prepared_dir: Path, out_dir: Path | None, preset: str, decoder: str, fixed_length: bool,
    iterations: int | None, learning_rate: float | None, seed: int, schedule: str | None, prior: str,
    no_flags: bool, no_state_to_head: bool, resume: bool, init_from: Path | None, refit_normalisation: bool,
    freeze_encoder: bool, modes: int, mode_loss: str, threads: int | None,
) -> None:
    """Train POVL (NLL, Adam) with validation, best/last checkpoints and early stopping.

    The best checkpoint is selected on the validation split's cumulative Cartesian RMSE to 5 s and
    saved with its sigma calibration fitted on that split. Under torchrun it trains data-parallel
    (gloo on CPU, nccl on GPU).
    """
    from dataclasses import replace

    from povl.models import MODEL_PRESETS, TRAIN_PRESETS
    from povl.train import train as run_train

    _use_threads(threads)
    init = None
    if init_from is not None:
        from povl.models import load_checkpoint
        from povl.train.loop import InitFrom

        model_config = load_checkpoint(init_from)[0].config
        init = InitFrom(init_from, refit_normalisation=refit_normalisation, freeze_encoder=freeze_encoder)
    elif refit_normalisation or freeze_encoder:
        raise PovlInputError("--refit-normalisation and --freeze-encoder need --init-from")
    else:
        model_config = replace(MODEL_PRESETS[preset], decoder=decoder, prior=prior, existence_flags=not no_flags,
                               state_to_head=not no_state_to_head, modes=modes)
    train_config = replace(TRAIN_PRESETS[preset], fixed_length=fixed_length, seed=seed, mode_loss=mode_loss)
    if schedule is not None:
        warmup = train_config.warmup_iterations or max(1, train_config.max_iterations // 25)
        train_config = replace(train_config, schedule=schedule, warmup_iterations=warmup)
    if iterations is not None:
        train_config = replace(train_config, max_iterations=iterations)
    if learning_rate is not None:
        train_config = replace(train_config, learning_rate=learning_rate)
    if out_dir is None:
        suffix = ("-fixed15" if fixed_length else "") + ("-ar" if decoder == "autoregressive" else "") \
            + (f"-k{modes}" if modes > 1 else "")
        out_dir = Path("runs") / f"{preset}{suffix}"
    result = run_train(prepared_dir, out_dir, model_config, train_config, resume=resume, init=init)
    click.echo(json.dumps({"out": str(result.out_dir), "iterations": result.iterations,
                           "best_val_rmse_m": round(result.best_val_rmse, 4),
                           "stopped_early": result.stopped_early}, indent=2))


@cli.command()
@click.option("--data", "prepared_dir", type=click.Path(file_okay=False, path_type=Path),
              default=DEFAULT_PREPARED_DIR, show_default=True, help="Prepared samples (povl prepare).")
@click.option("--model", "models", multiple=True, metavar="NAME=CHECKPOINT[,CHECKPOINT...]",
              help="A trained model to evaluate (repeatable), e.g. POVL=runs/small/best; several checkpoints "
                   "joined by commas are one deep ensemble (the moment-matched mixture of their forecasts).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("runs") / "evaluation",
              show_default=True)
@click.option("--max-samples", type=click.IntRange(min=100), default=200_000, show_default=True,
              help="A seeded subset of the test samples of at most this size.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--fit-on", "fit_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Prepared folder whose train split fits the baselines' error scales and LS "
                   "(default: --data's; use the models' training data to test on foreign recordings).")
@threads_option
def evaluate(prepared_dir: Path, models: tuple[str, ...], out_dir: Path, max_samples: int, seed: int,
             fit_dir: Path | None, threads: int | None) -> None:
    """Evaluate CV, CA, LS and trained models on the test recordings: tables (MD/CSV/JSON) and figures."""
    from povl.eval import evaluate as run_evaluate
    from povl.eval.evaluate import parse_model_specs

    _use_threads(threads)
    checkpoints = parse_model_specs(models)
    run_evaluate(prepared_dir, out_dir, checkpoints, max_samples=max_samples, seed=seed, fit_dir=fit_dir)
    click.echo((out_dir / "table.md").read_text(encoding="utf-8"))


@cli.command()
@click.option("--model", "checkpoint", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="The trained checkpoint, e.g. checkpoints/small.")
@click.option("--data", "prepared_dirs", type=click.Path(file_okay=False, path_type=Path), multiple=True,
              required=True, help="Prepared folder whose val split the calibration is fitted on (repeatable: "
                                  "the fit is the worst case over the folders).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder of the recalibrated checkpoint (a new one).")
@click.option("--samples", type=click.IntRange(min=100), default=20_000, show_default=True,
              help="A seeded subset of each folder's val samples of at most this size.")
@click.option("--seed", type=int, default=0, show_default=True)
def calibrate(checkpoint: Path, prepared_dirs: tuple[Path, ...], out_dir: Path, samples: int, seed: int) -> None:
    """Refit a checkpoint's sigma calibration on the val split of your own prepared recordings."""
    from povl.train.recalibrate import recalibrate

    report = recalibrate(checkpoint, list(prepared_dirs), out_dir, samples=samples, seed=seed)
    steps = [k for k in (5, 15, 25) if k <= len(report["factor"])]  # 1, 3, 5 s
    rows = [{"folder": name, "samples": entry["samples"],
             **{f"{k / 5:g} s before": f"{entry['before']['within_1sigma'][k - 1]:.0%} / "
                                       f"{entry['before']['within_2sigma'][k - 1]:.0%}" for k in steps},
             **{f"{k / 5:g} s after": f"{entry['after']['within_1sigma'][k - 1]:.0%} / "
                                      f"{entry['after']['within_2sigma'][k - 1]:.0%}" for k in steps}}
            for name, entry in report["folders"].items()]
    click.echo(f"1-sigma / 2-sigma ellipse shares on the val split (ideal 39% / 86%); wrote {out_dir}")
    click.echo(_table(rows))


@cli.command()
@click.option("--model", "checkpoint", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="The trained checkpoint, e.g. checkpoints/small.")
@click.option("--data", "prepared_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="The prepared folder the model was trained on: the guard is fitted on its train split, "
                   "its weight inside the training support on its val split.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder of the guarded checkpoint (a new one).")
@click.option("--samples", type=click.IntRange(min=100), default=20_000, show_default=True,
              help="Seeded subsets of the train and val samples of at most this size.")
@click.option("--seed", type=int, default=0, show_default=True)
def guard(checkpoint: Path, prepared_dir: Path, out_dir: Path, samples: int, seed: int) -> None:
    """Fit a checkpoint's evidence guard: toward LS, and wider, outside its training data.

    Training fits the guard itself; this refits it, or gives one to a checkpoint trained before
    the guard existed. The weights and the sigma calibration do not change.
    """
    from povl.train.guard import guard_checkpoint

    report = guard_checkpoint(checkpoint, prepared_dir, out_dir, samples=samples, seed=seed)
    click.echo(json.dumps({"out": str(out_dir), **{k: report[k] for k in (
        "threshold_d2", "base_weight", "unseen_lane_pairs", "val_share_outside_support")}}, indent=2))


@cli.command()
@click.option("--data", "prepared_dir", type=click.Path(file_okay=False, path_type=Path),
              default=DEFAULT_PREPARED_DIR, show_default=True, help="Prepared samples (povl prepare).")
@click.option("--model", "checkpoint", type=click.Path(file_okay=False, path_type=Path),
              default=DEFAULT_CHECKPOINT, show_default=True,
              help="POVL checkpoint whose predictions the planner uses (next to GT and CV).")
@click.option("--no-model", is_flag=True, help="Plan with GT and CV predictions only.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("runs") / "planning",
              show_default=True)
@click.option("--scenarios", "kind", type=click.Choice(["merge", "paper"]), default="merge", show_default=True,
              help="merge: one scenario per merging vehicle, from 4 s before its recorded merge (or its first "
                   "acceleration-lane step) until 5 s after the EV's merge, the lane's end or 20 s; "
                   "paper: 5-s scenarios from each of --start-offsets.")
@click.option("--start-offsets", default="0,5,10", show_default=True,
              help="With --scenarios paper: start steps (5 Hz) after each merging vehicle's first step on the "
                   "acceleration lane.")
@click.option("--fixed-model", "fixed_checkpoint", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="A fixed-length (15-step) checkpoint to plan with as a fourth forecaster, FL "
                   "(e.g. checkpoints/small-fixed15); CV until it has 15 frames of a vehicle.")
@click.option("--sensitivity", is_flag=True,
              help="Also plan with GT displaced by Gaussian noise of 0.5, 1 and 2 m (the study's own check).")
@click.option("--self-check", is_flag=True,
              help="Also plan with GT displaced as POVL and as CV err on the validation split (GT~POVL, GT~CV; "
                   "replay) and check that the study ranks GT < GT~POVL < GT~CV.")
@click.option("--log-steps", is_flag=True,
              help="Write every scenario's per-step log (world, forecasts, plans, metrics) to OUT/log/.")
@click.option("--max-scenarios", type=click.IntRange(min=1), default=None,
              help="Run at most this many scenarios, spread evenly over all of them (default: all).")
@click.option("--mode", type=click.Choice(["safe", "paper"]), default="safe", show_default=True,
              help="safe: headway, lag and road constraints, fail-safe braking, σ-widened field; "
                   "paper: the paper's cost and bounds only.")
@click.option("--solver", type=click.Choice(["ipopt", "sqp", "rti"]), default="ipopt", show_default=True,
              help="IPOPT; CasADi's SQP method with qpOASES; or the real-time iteration (one Gauss-Newton QP "
                   "per step, PIQP, IPOPT when it fails).")
@click.option("--sigma-factor", type=click.FloatRange(min=0.0, max=5.0), default=1.0, show_default=True,
              help="Safe mode: obstacle fields and constraint margins grow by this many forecast σ.")
@click.option("--margins", type=click.Choice(["scaled", "calibrated"]), default="scaled", show_default=True,
              help="Safe mode: the constraints keep --sigma-factor × σ (scaled), or × each forecaster's 90 % "
                   "quantile of |error|/σ on the validation split per observation length and step (calibrated; "
                   "the field's σ-reach capped at 2 m).")
@click.option("--occlusion", is_flag=True,
              help="The EV does not perceive vehicles hidden behind others (every line of sight blocked).")
@click.option("--perception-range", type=click.FloatRange(min=20.0, max=300.0), default=150.0, show_default=True,
              help="Centre distance [m] within which the EV perceives a vehicle; 40-60 m detects vehicles late, "
                   "so that many are planned for from few observed frames.")
@click.option("--world", type=click.Choice(["replay", "sumo", "idm"]), default="replay", show_default=True,
              help="replay: the others replay their recording; sumo: SUMO's drivers, co-simulated with the EV, "
                   "react to it (recordings this project generated only); idm: the recorded vehicles follow "
                   "their paths and brake for the EV with the IDM (any recording). No GT in the reactive two.")
@click.option("--no-gap-choice", is_flag=True,
              help="Leave the merge decision to the fixed gap-acceptance rule alone: no candidate gaps or later "
                   "commits are weighed against the forecasts (the gap choice's baseline).")
@click.option("--modes-model", "modes_checkpoint", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="A K-mode checkpoint (povl train --modes K) to plan with twice: POVL-K (its moment-matched "
                   "forecast, one plan) and POVL-KC (its modes: the contingency planner keeps a way out).")
@click.option("--recently-observed-only", is_flag=True,
              help="Run only the recently-observed stratum's scenarios (of those --max-scenarios picks; decided "
                   "from the recording and the perception alone), e.g. to give it power in the slow SUMO world.")
@click.option("--workers", type=click.IntRange(min=1), default=None, help="Parallel processes (default: cores).")
@executor_options
def plan(prepared_dir: Path, checkpoint: Path, no_model: bool, out_dir: Path, kind: str, start_offsets: str,
         fixed_checkpoint: Path | None, sensitivity: bool, self_check: bool, log_steps: bool,
         max_scenarios: int | None, mode: str,
         solver: str, sigma_factor: float, margins: str, occlusion: bool, perception_range: float, world: str,
         no_gap_choice: bool, modes_checkpoint: Path | None, recently_observed_only: bool, workers: int | None,
         executor_kind: str, ray_address: str | None) -> None:
    """Closed-loop merging study on the test recordings with the MPC: Table II, closed-loop outcomes, paired
    differences with intervals, figures. Resumes from the per-scenario results in OUT/scenarios."""
    from povl.study.config import SENSITIVITY_LEVELS_M, StudyConfig, parse_start_offsets, planner_settings
    from povl.study.runner import run

    offsets = parse_start_offsets(start_offsets)  # checked even when unused: a typo is said, not ignored
    config = StudyConfig(
        prepared_dir, None if no_model else checkpoint, fixed_checkpoint, None if kind == "merge" else offsets,
        max_scenarios,
        SENSITIVITY_LEVELS_M if sensitivity else (), world, log_steps,
        params=planner_settings(mode, solver, sigma_factor, occlusion, perception_range, not no_gap_choice),
        margins=margins,
        self_check=self_check,
        recently_observed_only=recently_observed_only,
        modes_checkpoint=modes_checkpoint,
    )
    run(config, out_dir, executor=_executor(executor_kind, workers, ray_address))
    click.echo((out_dir / "table.md").read_text(encoding="utf-8"))


@cli.command()
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("runs") / "demo",
              show_default=True, help="The run folder.")
@click.option("--data", "data_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="An exiD-format dataset to use instead of simulating the default benchmark.")
@click.option("--splits", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Splits file for --data (YAML with train/val/test recording ids).")
@click.option("--preset", type=click.Choice(["small", "tiny", "paper"]), default="small", show_default=True)
@click.option("--iterations", type=click.IntRange(min=1), default=1500, show_default=True,
              help="Training steps (the demo budget).")
@click.option("--val-every", type=click.IntRange(min=1), default=250, show_default=True)
@click.option("--reuse-checkpoint", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Use this checkpoint instead of training if it was trained on exactly these recordings.")
@click.option("--eval-samples", type=click.IntRange(min=100), default=50_000, show_default=True)
@click.option("--plan-scenarios", type=click.IntRange(min=1), default=32, show_default=True)
@click.option("--reactive-scenarios", type=click.IntRange(min=0), default=12, show_default=True,
              help="Scenarios of the short study in the SUMO world (0: none; generated recordings only).")
@click.option("--workers", type=click.IntRange(min=1), default=None, help="Parallel processes (default: cores).")
@click.option("--train-noise", "train_noise", type=(click.FloatRange(min=0.0, max=1.0),
                                                    click.FloatRange(min=0.0, max=1.0)),
              default=DEFAULT_TRAIN_NOISE_M, show_default=True, metavar="MIN MAX",
              help="The tracking-noise augmentation [m] of the recordings training learns and calibrates on "
                   "(as povl prepare --train-noise).")
@click.option("--no-train-noise", is_flag=True, help="Train on the recordings as they are.")
@click.option("--seed", type=int, default=0, show_default=True)
def demo(out_dir: Path, data_dir: Path | None, splits: Path | None, preset: str, iterations: int, val_every: int,
         reuse_checkpoint: Path | None, eval_samples: int, plan_scenarios: int, reactive_scenarios: int,
         workers: int | None, train_noise: tuple[float, float], no_train_noise: bool, seed: int) -> None:
    """The whole study: simulate, prepare, train, evaluate, plan; one run folder with report.html/report.md.

    Rerun the same command to continue an interrupted demo: finished stages are reused.
    """
    from povl.demo import DemoConfig, run_demo

    _use_threads(None)  # the stages in this process (train, evaluate) use the cores free at the start
    config = DemoConfig(out=out_dir, data=data_dir, splits=splits, preset=preset, iterations=iterations,
                        val_every=val_every, reuse_checkpoint=reuse_checkpoint, eval_samples=eval_samples,
                        plan_scenarios=plan_scenarios, reactive_scenarios=reactive_scenarios, workers=workers,
                        train_noise=None if no_train_noise else train_noise, seed=seed)
    result = run_demo(config)
    click.echo((out_dir / "report.md").read_text(encoding="utf-8").split("## Figures")[0])
    click.echo(f"report: {result['report']}")


@cli.command()
@click.argument("map_path", metavar="MAP.osm", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--site", "site_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Check this site file against the map instead of deriving the roles.")
@click.option("--write", "write_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Site file to write for editing [default: <map name>.yaml in the current folder, "
                   "never over an existing one].")
@click.option("--png", "png_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Picture of the lane roles [default: <map name>.png in the current folder].")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def sites(map_path: Path, site_file: Path | None, write_path: Path | None, png_path: Path | None,
          as_json: bool) -> None:
    """Derive the carriageways, lanes and ramps of a lanelet2 map; draw them and write the site file.

    Prints what was derived (carriageways, ramps by kind, lane counts, lengths), draws the lane
    roles on the map as a PNG to check by eye, and writes the site file (schema in
    docs/site-file.md) to edit and save as maps/sites/<map name>.yaml beside the map's folder.
    A map that does not derive gets a skeleton site file listing its lanelets, and exit status 2.
    """
    from povl.road.site_report import derive_site, summary_text

    summary = derive_site(map_path, site_file, write_path, png_path)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return
    click.echo(summary_text(summary))
    click.echo(f"wrote {summary['png']}" + ("" if summary["site_file"] is None else f" and {summary['site_file']}"))


@cli.command()
@click.argument("tracks", type=click.Path(path_type=Path))
@click.option("--map", "map_path", type=click.Path(path_type=Path), default=None,
              help="exiD: lanelet2 map (default: ../maps/lanelet2/<locationId>_*.osm).")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the summary to this JSON file.")
def inspect(tracks: Path, map_path: Path | None, json_out: Path | None) -> None:
    """Read and validate a recording (exiD or highD NN_tracks.csv) and summarise it."""
    from povl.atomic import write_json_atomic
    from povl.data import read_recording

    recording = read_recording(tracks, map_path)
    summary = recording.summary()
    if json_out is not None:
        write_json_atomic(json_out, summary)
    click.echo(json.dumps(summary, indent=2))


@cli.command()
@click.argument("tracks", type=click.Path(path_type=Path))
@click.option("--model", type=click.Path(path_type=Path), default=DEFAULT_CHECKPOINT, show_default=True,
              help="A checkpoint folder, or a model exported with povl export (.onnx).")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Forecast file to write (.parquet; columns in docs/forecasts.md).")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@threads_option
def predict(tracks: Path, model: Path, out: Path, as_json: bool, threads: int | None) -> None:
    """Stream a recording (exiD or highD NN_tracks.csv) frame by frame and write every vehicle's forecasts."""
    from povl.online.forecast import predict_recording

    _use_threads(threads)
    summary = predict_recording(tracks, model, out, progress=not as_json)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        click.echo(f"wrote {summary['forecasts']} forecasts of {summary['vehicles']} vehicles to {out}")


@cli.command()
@click.argument("tracks", type=click.Path(path_type=Path))
@click.option("--forecasts", "forecast_files", type=click.Path(dir_okay=False, path_type=Path), multiple=True,
              help="A povl predict file of this recording (repeat for several models).")
@click.option("--plan-log", "plan_logs", type=click.Path(dir_okay=False, path_type=Path), multiple=True,
              help="A per-step log of povl plan --log-steps of a scenario of this recording (repeatable).")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=Path("view.html"), show_default=True,
              help="The page to write (one self-contained HTML file).")
@click.option("--start", "start_s", type=click.FloatRange(min=0.0), default=None,
              help="Show from this time [s after the recording's first frame].")
@click.option("--end", "end_s", type=click.FloatRange(min=0.0), default=None, help="Show until this time [s].")
@click.option("--rate", "rate_hz", type=click.FloatRange(min=0.1, max=100.0), default=5.0, show_default=True,
              help="Frames shown per second of recording.")
@click.option("--serve", is_flag=True, help="Also serve the page on http://127.0.0.1 until interrupted.")
@click.option("--port", type=click.IntRange(min=0, max=65535), default=8765, show_default=True)
def view(tracks: Path, forecast_files: tuple[Path, ...], plan_logs: tuple[Path, ...], out: Path,
         start_s: float | None, end_s: float | None, rate_hz: float, serve: bool, port: int) -> None:
    """Write a self-contained HTML page of a recording: its map, vehicles moving, forecasts, planning scenarios."""
    from povl.view import build_view

    summary = build_view(tracks, out, forecast_files, plan_logs, start_s, end_s, rate_hz)
    click.echo(json.dumps(summary, indent=2))
    if serve:
        import functools
        import http.server

        handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(out.resolve().parent))
        with http.server.ThreadingHTTPServer(("127.0.0.1", port), handler) as server:
            click.echo(f"serving http://127.0.0.1:{server.server_address[1]}/{out.name} (Ctrl-C stops)")
            server.serve_forever()


@cli.command()
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="The .onnx file to write (weights and the checkpoint's metadata in one file).")
@click.option("--precision", type=click.Choice(["fp32", "int8"]), default="fp32", show_default=True,
              help="int8: ONNX Runtime's dynamic quantisation of the weights' matrix products.")
@click.option("--data", "prepared_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="With int8: a prepared folder whose training samples measure the int8 error.")
def export(checkpoint: Path, out: Path, precision: str, prepared_dir: Path | None) -> None:
    """Export a checkpoint to ONNX for ONNX Runtime (povl predict --model FILE.onnx reads it)."""
    from povl.models import load_checkpoint
    from povl.models.export import export_onnx

    model, meta = load_checkpoint(checkpoint)
    calibration = None
    if prepared_dir is not None:
        from povl.eval.evaluate import observation_samples

        calibration = observation_samples(prepared_dir)
    click.echo(json.dumps(export_onnx(model, meta, out, precision, calibration), indent=2))


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point: bad input exits with status 2 and one line on stderr, never a traceback."""
    try:
        cli.main(args=list(argv) if argv is not None else None, prog_name="povl", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except PovlInputError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except SimulationError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        sys.exit(130)


def run() -> None:
    """The ``povl`` executable (and ``python -m povl``): :func:`main`, then the process ends with its
    exit status once Python's own exit handlers have run, without the native libraries' teardown:
    pyarrow's CSV thread pool can abort an exiting process ("terminate called without an active
    exception", apache/arrow#34314), which would turn a clean one-line error into a crash now and then."""
    code: int = 0
    try:
        main()
    except SystemExit as exc:
        if isinstance(exc.code, int):
            code = exc.code
        elif exc.code is not None:
            print(exc.code, file=sys.stderr)
            code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    atexit._run_exitfuncs()  # temporary folders' finalizers, logging, multiprocessing
    os._exit(code)


if __name__ == "__main__":
    run()
