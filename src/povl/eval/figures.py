"""Figures of the prediction evaluation (matplotlib, written as PNG)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Ellipse

from povl.atomic import save_png


def plot_rmse_vs_horizon(results: dict[str, Any], path: Path) -> None:
    """RMSE [m] against prediction horizon, both definitions, every model."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, key, title in ((axes[0], "rmse_cumulative", "cumulative to the horizon"),
                           (axes[1], "rmse_at_step", "at the horizon step")):
        for name, m in results["models"].items():
            ax.plot(results["horizons_s"], m[key], marker="o", label=name)
        ax.set_title(f"RMSE, {title}")
        ax.set_xlabel("prediction horizon [s]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("RMSE [m]")
    axes[0].legend()
    save_png(fig, path)


def plot_rmse_vs_observation_length(results: dict[str, Any], path: Path) -> None:
    """RMSE at 5 s (cumulative and at-step) against observed steps (the paper's Fig. 3)."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=False)
    for ax, key, title in ((axes[0], "cumulative", "cumulative to 5 s"), (axes[1], "at_step", "at 5 s")):
        for name, m in results["models"].items():
            lengths = sorted(int(k) for k in m["by_observation_length"])
            values = [m["by_observation_length"][str(k)][key][-1] for k in lengths]
            ax.plot(np.array(lengths) / 5.0, values, marker=".", label=name)
        ax.set_title(f"RMSE {title}")
        ax.set_xlabel("observation length [s] (steps / 5 Hz)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("RMSE [m]")
    axes[0].legend()
    save_png(fig, path)


def plot_examples(examples: list[dict[str, Any]], jobs: list[Any], path: Path) -> None:
    """A few predictions on the map: lane boundaries, truth, predicted means with 1-sigma ellipses at 1-s marks."""
    by_case: dict[tuple[int, int], list[dict[str, Any]]] = {}
    for ex in examples:
        by_case.setdefault((ex["recording"], ex["row"]), []).append(ex)
    cases = list(by_case.items())[:4]
    roads = {job[0]["recording_id"]: job[3] for job in jobs}
    fig, axes = plt.subplots(len(cases), 1, figsize=(11, 3.2 * max(len(cases), 1)), squeeze=False)
    for ax, ((rid, _), preds) in zip(axes[:, 0], cases, strict=False):
        truth = np.array(preds[0]["truth"])
        road = next(iter(roads[rid].values()))
        centre = truth.mean(axis=0)
        grid = road.grid_s
        for b in road.boundaries:
            x, y = road.main_path.to_cartesian(grid, b)
            ax.plot(x, y, color="0.75", lw=0.8)
        ax.plot(truth[:, 0], truth[:, 1], "k.-", lw=1.2, ms=3, label="ground truth")
        for ex in preds:
            xy = np.array(ex["xy"])
            line, = ax.plot(xy[:, 0], xy[:, 1], ".-", lw=1, ms=3, label=ex["model"])
            for k in range(4, len(xy), 5):  # 1-sigma ellipse of the Cartesian covariance at each second
                vals, vecs = np.linalg.eigh(np.array(ex["cov"][k]))
                angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
                ax.add_patch(Ellipse(xy[k], 2 * np.sqrt(max(vals[1], 0)), 2 * np.sqrt(max(vals[0], 0)),
                                     angle=angle, fill=False, color=line.get_color(), lw=0.8))
        ax.set_xlim(centre[0] - 90, centre[0] + 90)
        ax.set_ylim(centre[1] - 25, centre[1] + 25)
        ax.set_aspect("equal")
        ax.set_title(f"recording {rid}, observed {preds[0]['length']} steps")
    axes[0, 0].legend(fontsize=8, loc="upper left")
    save_png(fig, path)

