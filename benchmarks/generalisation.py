"""Generalisation protocol: leave-one-site-out folds, extra seeds and ablations (prints JSON).

Every run is ``povl prepare`` -> ``povl train`` -> ``povl evaluate`` on CPU, resumable: a run whose
training finished is not trained again, an interrupted one continues with ``--resume``, and a run
whose evaluation exists is only summarised. Runs live in ``--out/<tag>/<run>/``.

* ``loso``: for each location of the ``--data`` benchmark, train on the other locations' train and
  val recordings (their test recordings validate too; and on the train/val recordings of every
  ``--extra`` folder, e.g. the wide benchmark), test on **all** recordings of the held-out location.
* ``split``: the benchmark's own splits (test: its test recordings), e.g. for extra seeds.

``--train-noise MIN MAX`` prepares the train and val recordings with ``povl prepare --train-noise`` (their
own prepared folders). ``--train-args`` passes options to ``povl train`` (an ablation: ``--prior none``, ``--no-flags``,
``--no-state-to-head``, ``--schedule constant``); ``--iterations`` is the budget of each run (the
schedule decays over it).

Usage:
    python benchmarks/generalisation.py loso --tag full --iterations 3000 [--extra povl_data/benchmark-wide]
    python benchmarks/generalisation.py split --tag seeds --seeds 1 2 --iterations 3000
    python benchmarks/generalisation.py split --tag abl-no-flags --train-args=--no-flags --iterations 2000
    python benchmarks/generalisation.py summary --tag full
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import yaml

from machine import machine

REPO = Path(__file__).resolve().parents[1]
POVL = [sys.executable, "-m", "povl"]
EVAL_SAMPLES = 50_000


def recordings_of(folder: Path) -> pd.DataFrame:
    """``recording_id``, ``location_id`` and the benchmark split of every recording of ``folder``."""
    data = folder / "data" if (folder / "data").is_dir() else folder
    rows = []
    for meta in sorted(data.glob("*_recordingMeta.csv")):
        frame = pd.read_csv(meta, nrows=1)
        rows.append({"recording_id": int(frame["recordingId"].iloc[0]),
                     "location_id": int(frame["locationId"].iloc[0])})
    table = pd.DataFrame(rows)
    bench = folder / "benchmark.json"
    splits = {}
    if bench.is_file():
        splits = {int(r["recording_id"]): r["split"] for r in json.loads(bench.read_text())["config"]["recordings"]}
    table["split"] = table["recording_id"].map(splits).fillna("train")
    return table


def fold_splits(main: pd.DataFrame, extras: list[pd.DataFrame], held_out: int | None) -> dict[str, list[int]]:
    """Splits of one run: ``held_out`` location tests on all its recordings (``None``: the benchmark's splits)."""
    out: dict[str, list[int]] = {"train": [], "val": [], "test": []}
    for row in main.itertuples():
        if held_out is None:
            out[row.split].append(row.recording_id)
        elif row.location_id == held_out:
            out["test"].append(row.recording_id)
        else:  # the other locations' test recordings validate
            out["train" if row.split == "train" else "val"].append(row.recording_id)
    for extra in extras:  # extra folders only ever train and validate
        for row in extra.itertuples():
            out["val" if row.split == "val" else "train"].append(row.recording_id)
    return {k: sorted(v) for k, v in out.items()}


def _run(cmd: list[str], log: Path) -> None:
    with open(log, "a") as handle:
        handle.write(f"$ {shlex.join(cmd)}\n")
        handle.flush()
        proc = subprocess.run(cmd, cwd=REPO, stdout=handle, stderr=subprocess.STDOUT, check=False)
    if proc.returncode:
        raise SystemExit(f"failed ({proc.returncode}): {shlex.join(cmd)} (see {log})")


def run_one(name: str, run_dir: Path, prepared: Path, data: list[Path], splits: dict[str, list[int]],
            iterations: int, seed: int, train_args: list[str], prepare_args: list[str]) -> dict:
    """Prepare, train and evaluate one run (each stage skipped when already done)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    log = run_dir / "log.txt"
    prepared.mkdir(parents=True, exist_ok=True)
    splits_file = prepared / "splits.yaml"
    splits_file.write_text(yaml.safe_dump(splits))
    timings = {}
    start = time.perf_counter()
    _run([*POVL, "prepare", *[a for d in data for a in ("--data", str(d))], "--splits", str(splits_file),
          "--out", str(prepared), *prepare_args, "--json"], log)
    timings["prepare_s"] = time.perf_counter() - start
    train_dir = run_dir / "train"
    last = train_dir / "last" / "config.json"
    done = last.is_file() and json.loads(last.read_text())["train_state"]["iteration"] >= iterations
    start = time.perf_counter()
    if not done:
        cmd = [*POVL, "train", "--data", str(prepared), "--out", str(train_dir), "--iterations", str(iterations),
               "--seed", str(seed), *train_args]
        _run([*cmd, "--resume"] if last.is_file() else cmd, log)
    timings["train_s"] = time.perf_counter() - start
    eval_dir = run_dir / "eval"
    if not (eval_dir / "metrics.json").is_file() or (eval_dir / "metrics.json").stat().st_mtime < (
            train_dir / "best" / "model.safetensors").stat().st_mtime:
        _run([*POVL, "evaluate", "--data", str(prepared), "--model", f"POVL={train_dir / 'best'}",
              "--out", str(eval_dir), "--max-samples", str(EVAL_SAMPLES)], log)
    return {"run": name, "splits": splits, "iterations": iterations, "seed": seed, "train_args": train_args,
            "prepare_args": prepare_args,
            "timings_s": timings, **summarise(eval_dir / "metrics.json", train_dir)}


def summarise(metrics_path: Path, train_dir: Path) -> dict:
    """The numbers the generalisation claims are checked on, from one evaluation."""
    metrics = json.loads(metrics_path.read_text())
    models = metrics["models"]
    out: dict = {"samples": metrics["samples"], "models": {}}
    for name, m in models.items():
        out["models"][name] = {
            "cumulative": m["rmse_cumulative"], "at_step": m["rmse_at_step"], "nll": m["nll"],
            "ci95_cumulative": m["ci95"]["cumulative"], "coverage": m["calibration"],
            "slow": m["by_speed"].get("< 2 m/s", {}).get("cumulative"),
        }
    povl, cv = models["POVL"], models["CV"]
    lengths = [k for k in povl["by_observation_length"] if k in cv["by_observation_length"]]
    out["checks"] = {
        "povl_below_cv_every_horizon": all(p < c for key in ("rmse_cumulative", "rmse_at_step")
                                           for p, c in zip(povl[key], cv[key], strict=True)),
        "povl_below_ls_every_horizon": all(p < c for key in ("rmse_cumulative", "rmse_at_step")
                                           for p, c in zip(povl[key], models["LS"][key], strict=True)),
        "povl_below_cv_every_length": all(
            p < c for n in lengths for key in ("cumulative", "at_step")
            for p, c in zip(povl["by_observation_length"][n][key], cv["by_observation_length"][n][key], strict=True)),
        "nll_below_cv": povl["nll"] < cv["nll"],
        "slow_below_cv": (out["models"]["POVL"]["slow"] is not None
                          and all(p < c for p, c in zip(out["models"]["POVL"]["slow"], out["models"]["CV"]["slow"],
                                                        strict=True))),
        "coverage_within_10_points": all(abs(a - 0.393) <= 0.10 and abs(b - 0.865) <= 0.10 for a, b in zip(
            povl["calibration"]["within_1sigma"], povl["calibration"]["within_2sigma"], strict=True)),
    }
    out["povl_over_cv_5s"] = povl["rmse_cumulative"][-1] / cv["rmse_cumulative"][-1]
    log = train_dir / "log.csv"
    if log.is_file():
        out["train_elapsed_s"] = float(pd.read_csv(log)["elapsed_s"].iloc[-1])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", choices=["loso", "split", "summary"])
    parser.add_argument("--data", type=Path, default=REPO / "povl_data" / "benchmark")
    parser.add_argument("--extra", type=Path, action="append", default=[],
                        help="Folders whose recordings join every run's train/val splits.")
    parser.add_argument("--out", type=Path, default=REPO / "runs" / "generalisation")
    parser.add_argument("--tag", default="full", help="Name of this set of runs (e.g. an ablation).")
    parser.add_argument("--iterations", type=int, default=3000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--fold", type=int, action="append", default=None, help="Only these held-out locations.")
    parser.add_argument("--train-args", default="",
                        help='Extra options for povl train, quoted and attached: --train-args="--no-flags".')
    parser.add_argument("--train-noise", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                        help="Tracking-noise augmentation [m] of the train and val recordings (povl prepare).")
    args = parser.parse_args()
    tag_dir = args.out / args.tag
    if args.mode == "summary":
        runs = [json.loads(p.read_text()) for p in sorted(tag_dir.glob("*/summary.json"))]
        print(json.dumps({"machine": machine(), "tag": args.tag, "runs": runs}, indent=2))
        return
    main_table = recordings_of(args.data)
    extras = [recordings_of(folder) for folder in args.extra]
    data = [args.data, *args.extra]
    extra_key = "+".join(folder.name for folder in args.extra) or "alone"
    prepare_args = [] if args.train_noise is None else ["--train-noise", *(f"{v:g}" for v in args.train_noise)]
    if args.train_noise is not None:
        extra_key += "-noise{:g}-{:g}".format(*args.train_noise)
    runs = []
    if args.mode == "loso":
        locations = sorted(main_table["location_id"].unique()) if args.fold is None else args.fold
        plan = [(f"site-{loc}-seed-{seed}", int(loc), seed) for loc in locations for seed in args.seeds]
    else:
        plan = [(f"split-seed-{seed}", None, seed) for seed in args.seeds]
    for name, held_out, seed in plan:
        splits = fold_splits(main_table, extras, held_out)
        prepared = args.out / "prepared" / f"{'split' if held_out is None else f'site-{held_out}'}-{extra_key}"
        summary = run_one(name, tag_dir / name, prepared, data, splits, args.iterations, seed,
                          shlex.split(args.train_args), prepare_args)
        summary["held_out_location"] = held_out
        (tag_dir / name / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        runs.append(summary)
    print(json.dumps({"machine": machine(), "tag": args.tag, "runs": runs}, indent=2))


if __name__ == "__main__":
    main()
