"""``povl evaluate``: every model on the test recordings, tables and figures.

Predictions (Frenet displacements in the frame of each target's path) are turned into Cartesian
positions with the recording's road model and compared with the recorded centres.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from povl.atomic import atomic_path, write_json_atomic, write_text_atomic
from povl.data import ExidRoad, Recording
from povl.errors import PovlInputError
from povl.eval.metrics import ade_fde, gaussian_nll, rmse_at_step, rmse_cumulative, squared_mahalanobis
from povl.features import Batch, FeatureConfig, PreparedRecording, make_batch, open_prepared, road_of
from povl.features.cache import read_source
from povl.features.split_samples import SplitSamples
from povl.models import (
    EnsemblePredictor,
    KinematicPredictor,
    LinearResidualPredictor,
    NeuralPredictor,
    Prediction,
    Predictor,
    load_checkpoint,
    require_matching_features,
)
from povl.models.baselines import V_S

CALIBRATION_SAMPLES = 20_000
BOOTSTRAP_DRAWS = 1000
PAIRED_REFERENCES = ("CV", "LS")  # every model's RMSE difference to these gets a paired interval
TRACK_CODE = 10_000_000  # sample track code: recording id * TRACK_CODE + track id
CHUNK = 8192
SPEED_BINS_MPS = (2.0, 8.0)  # current longitudinal speed groups: slow (queues), crawling, moving
PAPER_RMSE = {  # the paper's published RMSE [m] at 1..5 s
    "highD CV": [0.10, 0.33, 0.69, 1.17, 1.76], "highD POVL": [0.12, 0.18, 0.22, 0.53, 1.15],
    "exiD CV": [0.25, 0.63, 1.19, 1.92, 2.82], "exiD POVL": [0.17, 0.41, 0.76, 1.21, 1.75],
}


def _test_data(manifest: dict[str, Any], recordings, config: FeatureConfig, max_samples: int, seed: int):
    tests = [(rec, r) for rec, r in zip(manifest["recordings"], recordings, strict=True) if r.split == "test"]
    if not tests:
        raise PovlInputError("no test recording in the prepared folder")
    counts = np.array([len(r.arrays["sample_row"]) for _, r in tests])
    total = int(counts.sum())
    chosen = np.sort(np.random.default_rng([seed, 11]).choice(total, min(max_samples, total), replace=False))
    offsets = np.concatenate([[0], np.cumsum(counts)])
    for position, (record, rec) in enumerate(tests):
        local = chosen[(chosen >= offsets[position]) & (chosen < offsets[position + 1])] - offsets[position]
        if len(local) == 0:
            continue
        recording = read_source(record)
        yield record, rec, local, road_of(recording), _site_name(recording)


def _site_name(recording: Recording) -> str:
    """The location's name: the map's file stem (exiD), ``highD-<locationId>`` (highD)."""
    if isinstance(recording.road, ExidRoad):
        return Path(recording.road.map_path).stem
    return f"highD-{recording.location_id}"


def sample_sites(record: dict[str, Any], site: str, direction: NDArray[np.int64], ramp: NDArray[np.int64]
                 ) -> NDArray[np.object_]:
    """``site/carriageway/ramp`` of each sample from its road key and ramp index (``main`` without ramps)."""
    roads = record.get("roads", {})
    pairs, inverse = np.unique(np.stack([direction, ramp], axis=1), axis=0, return_inverse=True)
    labels = []
    for key, r in pairs.tolist():
        road = roads.get(str(key), {"name": f"road-{key}", "ramps": []})
        labels.append(f"{site}/{road['name']}/{road['ramps'][r] if 0 <= r < len(road['ramps']) else 'main'}")
    return np.asarray(labels, dtype=object)[inverse.ravel()]


def parse_model_specs(specs: Sequence[str]) -> dict[str, Path | list[Path]]:
    """``NAME=CHECKPOINT[,CHECKPOINT...]`` items (``povl evaluate --model``) as name -> checkpoint, or
    name -> the checkpoints of one deep ensemble."""
    checkpoints: dict[str, Path | list[Path]] = {}
    for item in specs:
        name, sep, folders = item.partition("=")
        parts = folders.split(",")
        if not sep or not name or not all(parts):
            raise PovlInputError(f"--model expects NAME=CHECKPOINT[,CHECKPOINT...], got {item!r}")
        paths = [Path(part) for part in parts]
        checkpoints[name] = paths[0] if len(paths) == 1 else paths
    return checkpoints


def observation_samples(prepared_dir: Path, count: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``count`` seeded training observations ``(N, T, F)`` of a prepared folder with their
    padding masks ``(N, T)`` (what the int8 export measures its error on)."""
    manifest, recordings = open_prepared(prepared_dir)
    batch = calibration_batch(recordings, FeatureConfig.from_json(manifest["config"]))
    if batch is None:
        raise PovlInputError(f"{prepared_dir}: no training samples")
    return batch.observation[:count], np.asarray(batch.padding_mask[:count])


def calibration_batch(recordings: list[PreparedRecording], config: FeatureConfig, seed: int = 0) -> Batch | None:
    """A seeded batch of up to ``CALIBRATION_SAMPLES`` train-split samples to fit the baselines on
    (``None`` without a train split)."""
    train = SplitSamples([r for r in recordings if r.split == "train"], config)
    if len(train) == 0:
        return None
    batch, _ = train.batch(train.draw(np.random.default_rng([seed, 5]), min(CALIBRATION_SAMPLES, len(train))))
    return batch


def evaluate(
    prepared_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    checkpoints: dict[str, Path | list[Path]],
    max_samples: int = 200_000,
    seed: int = 0,
    progress: bool = True,
    fit_dir: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Evaluate CV, CA, LS and every checkpoint on (a seeded subset of) the test split; write all outputs.

    A list of checkpoints under one name is evaluated as a deep ensemble
    (:class:`~povl.models.predictor.EnsemblePredictor`).

    The baselines' error scales and the least-squares fit come from the train split of ``fit_dir``
    (default: ``prepared_dir``), so that recordings of a foreign site or dataset can be tested
    against baselines fitted on the models' own training data.
    """
    out = Path(out_dir)
    manifest, recordings = open_prepared(prepared_dir)
    config = FeatureConfig.from_json(manifest["config"])
    dt = 1.0 / config.sample_rate_hz
    fit_manifest, fit_recordings = (manifest, recordings) if fit_dir is None else open_prepared(fit_dir)
    if FeatureConfig.from_json(fit_manifest["config"]) != config:
        raise PovlInputError(f"{fit_dir}: prepared with other feature settings than {prepared_dir}")
    calib = calibration_batch(fit_recordings, config, seed)
    if calib is None:
        raise PovlInputError(f"{fit_dir or prepared_dir}: no training samples to fit the baselines on (--fit-on)")
    predictors: list[Predictor] = []
    for kind in ("cv", "ca"):
        baseline = KinematicPredictor(kind, config.horizon, dt)
        baseline.calibrate(calib)
        predictors.append(baseline)
    linear = LinearResidualPredictor(config.horizon, dt)
    linear.fit(calib)
    predictors.append(linear)
    for name, folders in checkpoints.items():
        members = []
        for folder in [folders] if isinstance(folders, str | os.PathLike) else folders:
            model, meta = load_checkpoint(folder)
            require_matching_features(meta, manifest, folder)
            members.append(NeuralPredictor(model, name=name))
        predictors.append(members[0] if len(members) == 1 else EnsemblePredictor(members, name=name))

    names = [p.name for p in predictors]
    squared: dict[str, list[np.ndarray]] = {n: [] for n in names}
    mahalanobis: dict[str, list[np.ndarray]] = {n: [] for n in names}
    tracks_all: list[np.ndarray] = []
    nll_parts: dict[str, list[tuple[float, int]]] = {n: [] for n in names}
    lengths_all: list[np.ndarray] = []
    examples: list[dict[str, Any]] = []
    sites_all: list[np.ndarray] = []
    speeds_all: list[np.ndarray] = []
    jobs = list(_test_data(manifest, recordings, config, max_samples, seed))
    bar = tqdm(total=sum(len(j[2]) for j in jobs), desc="evaluate", unit="sample", disable=not progress)
    for record, rec, local, roads, site in jobs:
        a = rec.arrays
        direction = np.asarray(a["direction"])
        ramp = np.asarray(a["ramp"]).astype(np.int64)
        for i in range(0, len(local), CHUNK):
            rows = np.asarray(a["sample_row"][local[i : i + CHUNK]])
            lengths = np.asarray(a["sample_len"][local[i : i + CHUNK]]).astype(np.int64)
            batch = make_batch(a["features"], a["frenet"], a["path"], rows, lengths, config)
            sample_direction = direction[rows]
            truth = np.asarray(a["xy"])[rows[:, None] + np.arange(1, config.horizon + 1)[None, :]]
            for predictor in predictors:
                pred: Prediction = predictor.predict(batch)
                xy, cov_xy = pred.cartesian(batch, sample_direction, roads)
                squared[predictor.name].append(((xy - truth) ** 2).sum(-1))
                mahalanobis[predictor.name].append(squared_mahalanobis(pred.mean, pred.cov, batch.future))
                nll_parts[predictor.name].append(
                    (gaussian_nll(pred.mean, pred.cov, batch.future.astype(np.float64)), len(rows))
                )
                if len(examples) < 6 * len(predictors) and i == 0:
                    examples.append({"model": predictor.name, "recording": record["recording_id"],
                                     "row": int(rows[0]), "xy": xy[0].tolist(), "truth": truth[0].tolist(),
                                     "cov": cov_xy[0].tolist(), "origin": batch.origin[0].tolist(),
                                     "path": int(batch.path[0]), "length": int(lengths[0])})
            lengths_all.append(lengths)
            speeds_all.append(np.abs(batch.observation[:, -1, V_S]))
            tracks_all.append(int(record["recording_id"]) * TRACK_CODE + np.asarray(a["track_id"])[rows])
            sites_all.append(sample_sites(record, site, sample_direction.astype(np.int64), ramp[rows]))
            bar.update(len(rows))
    bar.close()
    lengths = np.concatenate(lengths_all)
    sites = np.concatenate(sites_all)
    speed_group = speed_groups(np.concatenate(speeds_all))
    _, track_index = np.unique(np.concatenate(tracks_all), return_inverse=True)
    weights = bootstrap_weights(int(track_index.max()) + 1, np.random.default_rng([seed, 17]))
    horizon_steps = [round(t * config.sample_rate_hz) for t in (1, 2, 3, 4, 5)]
    results: dict[str, Any] = {
        "samples": len(lengths),
        "horizons_s": [1, 2, 3, 4, 5],
        "definitions": {
            "at_step": "sqrt(mean over samples of squared Cartesian error at the horizon step)",
            "cumulative": "sqrt(mean over samples and all steps up to the horizon of squared error)",
        },
        "models": {},
        "paper": PAPER_RMSE,
        "intervals": f"95 % bootstrap over test tracks ({BOOTSTRAP_DRAWS} draws)",
        "calibration": "share of true positions inside the predicted 1-sigma / 2-sigma ellipse (ideal 39.3 % / 86.5 %)",
    }
    obs_lengths = list(range(config.min_observation, config.max_observation + 1))
    # every model's bootstrap resamples once: its own intervals and the paired ones read them
    draws = {name: _bootstrap_draws(np.concatenate(squared[name]), track_index, weights, horizon_steps)
             for name in names}
    for name in names:
        se = np.concatenate(squared[name])
        ade, fde = ade_fde(se)
        nll = sum(v * n for v, n in nll_parts[name]) / sum(n for _, n in nll_parts[name])
        by_length = {}
        for length in obs_lengths:
            sel = se[lengths == length]
            if len(sel):
                by_length[str(length)] = {"samples": len(sel),
                                          "at_step": rmse_at_step(sel, horizon_steps),
                                          "cumulative": rmse_cumulative(sel, horizon_steps)}
        by_site = {}
        for label in sorted(set(sites.tolist())):
            sel = se[sites == label]
            by_site[label] = {"samples": len(sel), "at_step": rmse_at_step(sel, horizon_steps),
                              "cumulative": rmse_cumulative(sel, horizon_steps)}
        by_speed = {}
        for label in speed_labels():
            sel = se[speed_group == label]
            if len(sel):
                by_speed[label] = {"samples": len(sel), "at_step": rmse_at_step(sel, horizon_steps),
                                   "cumulative": rmse_cumulative(sel, horizon_steps)}
        results["models"][name] = {
            "rmse_at_step": rmse_at_step(se, horizon_steps),
            "rmse_cumulative": rmse_cumulative(se, horizon_steps),
            "ade": ade, "fde": fde, "nll": nll, "by_observation_length": by_length, "by_site": by_site,
            "by_speed": by_speed,
            "ci95": _intervals(draws[name]),
            "calibration": ellipse_coverage(np.concatenate(mahalanobis[name]), horizon_steps),
            "paired_ci95": {reference: _difference_intervals(draws[name], draws[reference])
                            for reference in PAIRED_REFERENCES if reference in draws and reference != name},
        }
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "metrics.json", results)
    write_text_atomic(out / "table.md", markdown_table(results))
    write_text_atomic(out / "table_sites.md", site_table(results))
    write_text_atomic(out / "table_uncertainty.md", uncertainty_table(results))
    _write_csvs(results, out)
    from povl.eval.figures import plot_examples, plot_rmse_vs_horizon, plot_rmse_vs_observation_length

    plot_rmse_vs_horizon(results, out / "rmse_vs_horizon.png")
    plot_rmse_vs_observation_length(results, out / "rmse_vs_observation_length.png")
    plot_examples(examples, jobs, out / "examples.png")
    return results


def ellipse_coverage(mahalanobis_sq: NDArray[np.float64], horizon_steps: list[int]) -> dict[str, list[float]]:
    """Share of truths inside the 1-sigma and 2-sigma ellipses at each horizon step (ideal 0.393 / 0.865)."""
    at = mahalanobis_sq[:, [k - 1 for k in horizon_steps]]
    return {"within_1sigma": np.mean(at <= 1.0, axis=0).tolist(), "within_2sigma": np.mean(at <= 4.0, axis=0).tolist()}


def speed_labels() -> list[str]:
    """Names of the current-speed groups of :data:`SPEED_BINS_MPS`."""
    lo, hi = SPEED_BINS_MPS
    return [f"< {lo:g} m/s", f"{lo:g}-{hi:g} m/s", f">= {hi:g} m/s"]


def speed_groups(speed: NDArray[np.floating]) -> NDArray[np.object_]:
    """The speed group of each sample's current longitudinal speed [m/s]."""
    return np.asarray(speed_labels(), dtype=object)[np.digitize(speed, SPEED_BINS_MPS)]


def bootstrap_weights(n_tracks: int, rng: np.random.Generator) -> NDArray[np.float64]:
    """``(BOOTSTRAP_DRAWS, n_tracks)`` multiplicities of each track in each resample of the tracks."""
    return rng.multinomial(n_tracks, np.full(n_tracks, 1.0 / n_tracks), size=BOOTSTRAP_DRAWS).astype(np.float64)


def bootstrap_rmse(se: NDArray[np.float64], track: NDArray[np.int64], weights: NDArray[np.float64],
                   horizon_steps: list[int]) -> dict[str, list[list[float]]]:
    """95 % intervals of both RMSE definitions at each horizon, resampling whole test tracks.

    Args:
        se: ``(S, H)`` squared errors [m^2]; track: ``(S,)`` track index of each sample (0..T-1);
        weights: ``(D, T)`` resample multiplicities from :func:`bootstrap_weights`.
    """
    return _intervals(_bootstrap_draws(se, track, weights, horizon_steps))


def bootstrap_rmse_difference(se: NDArray[np.float64], reference: NDArray[np.float64], track: NDArray[np.int64],
                              weights: NDArray[np.float64], horizon_steps: list[int]) -> dict[str, list[list[float]]]:
    """Paired 95 % intervals of ``RMSE(se) - RMSE(reference)`` [m] for both definitions at each horizon:
    both models' errors on the same samples, resampled with the same whole test tracks (so an
    upper bound below 0 says the first model is better beyond the resampling noise).

    Args:
        se, reference: ``(S, H)`` squared errors [m^2] of the two models on the same samples.
        track, weights: as for :func:`bootstrap_rmse`.
    """
    return _difference_intervals(_bootstrap_draws(se, track, weights, horizon_steps),
                                 _bootstrap_draws(reference, track, weights, horizon_steps))


def _intervals(draws: dict[str, list[NDArray[np.float64]]]) -> dict[str, list[list[float]]]:
    """95 % percentile intervals of :func:`_bootstrap_draws`' resamples."""
    return {key: [np.percentile(d, [2.5, 97.5]).tolist() for d in per_horizon] for key, per_horizon in draws.items()}


def _difference_intervals(ours: dict[str, list[NDArray[np.float64]]],
                          theirs: dict[str, list[NDArray[np.float64]]]) -> dict[str, list[list[float]]]:
    """95 % intervals of the paired differences of two models' resamples (same track draws)."""
    return _intervals({key: [a - b for a, b in zip(ours[key], theirs[key], strict=True)] for key in ours})


def _bootstrap_draws(se: NDArray[np.float64], track: NDArray[np.int64], weights: NDArray[np.float64],
                     horizon_steps: list[int]) -> dict[str, list[NDArray[np.float64]]]:
    """``(D,)`` RMSE of each bootstrap resample, per definition and horizon."""
    n_tracks = weights.shape[1]
    count = np.bincount(track, minlength=n_tracks).astype(np.float64)
    cumulative = np.cumsum(se, axis=1)
    samples = np.maximum(weights @ count, 1.0)
    out: dict[str, list[NDArray[np.float64]]] = {"at_step": [], "cumulative": []}
    for k in horizon_steps:
        at = np.bincount(track, weights=se[:, k - 1], minlength=n_tracks)
        upto = np.bincount(track, weights=cumulative[:, k - 1], minlength=n_tracks)
        for key, sums, per in (("at_step", at, 1), ("cumulative", upto, k)):
            out[key].append(np.sqrt((weights @ sums) / (samples * per)))
    return out


def uncertainty_table(results: dict[str, Any]) -> str:
    """Cumulative RMSE with 95 % bootstrap intervals over test tracks, and the ellipses' coverage."""
    horizons = results["horizons_s"]
    lines = [f"**cumulative RMSE [m] with 95 % intervals** ({results['intervals']})", "",
             "| model | " + " | ".join(f"{t} s" for t in horizons) + " |", "|---|" + "---|" * len(horizons)]
    for name, m in results["models"].items():
        cells = [f"{v:.2f} [{lo:.2f}, {hi:.2f}]" for v, (lo, hi) in zip(m["rmse_cumulative"], m["ci95"]["cumulative"],
                                                                         strict=True)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", f"**calibration**: {results['calibration']}", "",
              "| model | " + " | ".join(f"{t} s 1σ / 2σ" for t in horizons) + " |", "|---|" + "---|" * len(horizons)]
    for name, m in results["models"].items():
        cal = m["calibration"]
        cells = [f"{a:.0%} / {b:.0%}" for a, b in zip(cal["within_1sigma"], cal["within_2sigma"], strict=True)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def markdown_table(results: dict[str, Any]) -> str:
    """The paper's layout: one row per model, RMSE at 1..5 s, for both definitions."""
    lines = []
    for key, title in (("rmse_cumulative", "cumulative RMSE to the horizon [m] (the paper's CV/POVL shape)"),
                       ("rmse_at_step", "at-step RMSE at the horizon [m]")):
        lines += [f"**{title}**, {results['samples']:,} test samples", "",
                  "| model | 1 s | 2 s | 3 s | 4 s | 5 s | ADE | FDE | NLL |", "|---|---|---|---|---|---|---|---|---|"]
        for name, m in results["models"].items():
            cells = " | ".join(f"{v:.2f}" for v in m[key])
            lines.append(f"| {name} | {cells} | {m['ade']:.2f} | {m['fde']:.2f} | {m['nll']:.2f} |")
        lines.append("")
    return "\n".join(lines)


def site_table(results: dict[str, Any]) -> str:
    """Cumulative RMSE at 1 and 5 s per site, carriageway and ramp (``site/carriageway/ramp``) and per
    current speed, per model."""
    names = list(results["models"])
    labels = list(next(iter(results["models"].values()))["by_site"]) if names else []
    lines = ["**cumulative RMSE [m] per site/carriageway/ramp** (a main-lane sample belongs to the nearest ramp)",
             "", "| site/carriageway/ramp | samples | " + " | ".join(f"{n} 1 s | {n} 5 s" for n in names) + " |",
             "|---|---|" + "---|---|" * len(names)]
    for label in labels:
        cells = []
        for name in names:
            v = results["models"][name]["by_site"][label]["cumulative"]
            cells += [f"{v[0]:.2f}", f"{v[-1]:.2f}"]
        samples = results["models"][names[0]]["by_site"][label]["samples"]
        lines.append(f"| {label} | {samples:,} | " + " | ".join(cells) + " |")
    lines += ["", "**cumulative RMSE [m] per current speed** (the target's longitudinal speed at the current step)",
              "", "| speed | samples | " + " | ".join(f"{n} 1 s | {n} 5 s" for n in names) + " |",
              "|---|---|" + "---|---|" * len(names)]
    for label in speed_labels():
        groups = [results["models"][n]["by_speed"].get(label) for n in names]
        if groups[0] is None:
            continue
        cells = [f"{g['cumulative'][i]:.2f}" for g in groups for i in (0, -1)]
        lines.append(f"| {label} | {groups[0]['samples']:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _write_csvs(results: dict[str, Any], out: Path) -> None:
    with atomic_path(out / "metrics_horizon.csv") as tmp, open(tmp, "w", newline="") as handle:
        w = csv.writer(handle)
        w.writerow(["model", "definition", "horizon_s", "rmse_m"])
        for name, m in results["models"].items():
            for key in ("rmse_at_step", "rmse_cumulative"):
                for t, v in zip(results["horizons_s"], m[key], strict=True):
                    w.writerow([name, key.removeprefix("rmse_"), t, f"{v:.5f}"])
    _write_grouped(results, "by_site", "site", out / "metrics_site.csv")
    _write_grouped(results, "by_observation_length", "observation_steps", out / "metrics_observation_length.csv")
    _write_grouped(results, "by_speed", "speed", out / "metrics_speed.csv")


def _write_grouped(results: dict[str, Any], group: str, column: str, path: Path) -> None:
    """One CSV row per model, group (site or observation length), RMSE definition and horizon."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as handle:
        w = csv.writer(handle)
        w.writerow(["model", column, "samples", "definition", "horizon_s", "rmse_m"])
        for name, m in results["models"].items():
            for label, v in m[group].items():
                for key in ("at_step", "cumulative"):
                    for t, r in zip(results["horizons_s"], v[key], strict=True):
                        w.writerow([name, label, v["samples"], key, t, f"{r:.5f}"])
