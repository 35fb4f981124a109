"""The study's Markdown report (``table.md``) from its metrics."""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from povl.study.comparisons import PAIRED_METRICS, SELF_CHECK_METRICS
from povl.study.summaries import METRICS, PAPER_IMPROVEMENT_PERCENT


def table_row(cells: Sequence[str]) -> str:
    """One Markdown table row; a ``|`` inside a cell (``mean |jerk|``) is escaped, so it stays one cell."""
    return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"


def split_row(line: str) -> list[str]:
    """The cells of a Markdown table row written by :func:`table_row` (escaped pipes restored)."""
    return [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]


def _fmt(value: Any, digits: int = 3) -> str:
    return "–" if value is None or (isinstance(value, float) and not np.isfinite(value)) else f"{value:.{digits}f}"


def _markdown(rows: Sequence[dict[str, Any]], keys: Sequence[str], digits: int = 2) -> list[str]:
    """A Markdown table of ``rows`` with the columns ``keys``."""
    out = [table_row(keys), "|" + "---|" * len(keys)]
    for row in rows:
        out.append(table_row([_fmt(row[k], digits) if isinstance(row[k], float) else str(row[k]) for k in keys]))
    return out


def _interval(result: dict[str, Any], digits: int = 3) -> str:
    lo, hi = result["ci95"]
    return "–" if not np.isfinite(result["mean"]) else \
        f"{result['mean']:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"


def _estimate(row: dict[str, Any], metric: str, digits: int = 3) -> str:
    """``mean [lo, hi]`` of ``metric`` in a sensitivity row (``–`` where it was not measured)."""
    value = row.get(metric, np.nan)
    if not np.isfinite(value):
        return "–"
    lo, hi = row[f"{metric}_ci95"]
    return f"{value:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _table_ii_lines(table: Sequence[dict[str, Any]], names: Sequence[str]) -> list[str]:
    """A Table II (per distance bin, iTTC, jerk and force per forecaster, (CV − POVL)/CV) as Markdown rows."""
    has_gain = "CV" in names and "POVL" in names
    head = ["plan distance <"]
    for _, label in METRICS:
        head += [f"{label} {n}" for n in names] + (["(CV−POVL)/CV"] if has_gain else [])
    lines = [table_row(head), "|" + "---|" * len(head)]
    for row in table:
        bound = row["plan_distance_below_m"]
        cells = ["all" if bound == "all" else f"{bound:g} m"]
        for key, _ in METRICS:
            cells += [_fmt(row[f"{key}_{n}"]) for n in names]
            if has_gain:
                gain = row[f"{key}_improvement_%"]
                cells.append("–" if not np.isfinite(gain) else f"{gain:+.1f} %")
        lines.append(table_row(cells))
    return lines


def markdown_tables(metrics: dict[str, Any]) -> str:
    """Table II, the closed-loop outcomes, the paired differences, the sensitivity check and the
    merges per density stratum, as Markdown."""
    names = metrics["forecasters"]
    lines = _table_ii_lines(metrics["table_ii"], names)
    steps_line = ", ".join(f"{n} {metrics['table_ii'][-1][f'steps_{n}']} "
                           f"({metrics['table_ii'][-1][f'steps_with_ttc_{n}']} with a TTC)" for n in names)
    out = [f"{metrics['scenarios']} scenarios ({metrics['scenario_kind']}). Table II: per bin of the distance "
           "from the EV's planned trajectory to the nearest vehicle within 50 m, iTTC = 1 / mean TTC over the "
           "steps with a time to collision (boxes at constant velocity, 5-s look-ahead), mean |longitudinal "
           f"jerk|, mean |F_u|. Steps per forecaster: {steps_line}.", "", *lines, ""]
    paper_protocol = metrics["scenario_kind"] == "paper" and metrics["params"]["mpc"]["mode"] == "paper"
    if paper_protocol and "table_ii_paper" in metrics:
        paper = PAPER_IMPROVEMENT_PERCENT
        out += ["Table II by the paper's protocol (replayed traffic, 5-s scenarios from several start steps, the "
                "paper's planner): a step is in bin < D when the farthest vehicle within 50 m is within D of the "
                "planned trajectory (the paper's \"max distance of the nearby vehicles\"), iTTC = mean over the "
                "bin's steps of the largest centre-distance iTTC (closing speed / distance). The paper's own "
                f"(CV−POVL)/CV: iTTC +{paper['ittc'][0]:.2f} % overall, +{paper['ittc'][1]:.2f} % within 3 m; jerk "
                f"+{paper['jerk'][0]:.2f} % / +{paper['jerk'][1]:.2f} %; force +{paper['force_kN'][0]:.2f} % / "
                f"+{paper['force_kN'][1]:.2f} % (its planner and exiD recordings, not these).", "",
                *_table_ii_lines(metrics["table_ii_paper"], names), ""]
    out += ["Closed-loop outcomes (nuPlan-like):", "", *_markdown(metrics["closed_loop"], [
        "forecaster", "scenarios", "at_fault", "at_fault_%_95ci", "collisions", "ttc_within_bound_%",
        "min_ttc_median_s", "drivable_%", "merged_%", "merge_time_median_s", "distance_mean_m", "comfortable_%",
        "mean_jerk", "failsafe_steps",
        "solver_failures", "plan_median_ms", "plan_p95_ms"], 1), ""]
    if any(r.get("gap_checks") for r in metrics["closed_loop"]):
        out += ["Gap decisions against the oracle given the true futures on the same states (pooled over the "
                "judged gap checks), aborted lane changes, and per scenario the mean time standing, TET and "
                "TIT (TTC* = 3 s, vehicles ahead and in the target lane):", "",
                *_markdown([r for r in metrics["closed_loop"] if r.get("gap_checks")], [
                    "forecaster", "gap_checks", "unsafe_accepts", "lost_chances", "decision_error_%", "aborts",
                    "standing_mean_s", "tet_mean_s", "tit_mean_s2"], 2), ""]
    for pair, rows in metrics.get("paired", {}).items():
        first, second = rows[0]["difference"].split(" − ") if rows else pair.split("-", 1)
        out += [f"Paired per-scenario differences {first} − {second}, mean [95 % interval, bootstrap over "
                "vehicles] (positive: the second is lower; lower is better for all but merge success and "
                "min TTC):", ""]
        strata_names = list(dict.fromkeys(r["stratum"] for r in rows))
        head = ["stratum", "scenarios", *(label for _, label in _paired_labels())]
        out += [table_row(head), "|" + "---|" * len(head)]
        for name in strata_names:
            mine = {r["metric"]: r for r in rows if r["stratum"] == name}
            count = max(r["scenarios"] for r in mine.values())
            out.append(table_row([name, str(count), *(_interval(mine[label]) for _, label in _paired_labels())]))
        out.append("")
    if "sensitivity" in metrics:
        check = metrics["sensitivity"]
        out += [f"Sensitivity check (replay world): {' < '.join(check['order'])} expected; "
                f"ranked in that order: **{'yes' if check['ranked'] else 'no'}**.", "",
                "| forecaster | scenarios | gap decision error rate [95 % CI] | at-fault rate [95 % CI] "
                "| mean min TTC [s] [95 % CI] |", "|---|---|---|---|---|"]
        for row in check["rows"]:
            out.append(f"| {row['forecaster']} | {row['scenarios']} | {_estimate(row, 'decision_error_rate')} | "
                       f"{_estimate(row, 'at_fault')} | {_estimate(row, 'min_ttc_s', 2)} |")
        out += ["", "| step | gap decision error rate difference | at-fault rate difference | min TTC difference [s] |",
                "|---|---|---|---|"]
        for step in check["steps"]:
            error = step.get("decision_error_rate")
            out.append(f"| {step['pair']} | {_interval(error) if error else '–'} | {_interval(step['at_fault'])} | "
                       f"{_interval(step['min_ttc_s'], 2)} |")
        out.append("")
    if "self_check" in metrics:
        out += _self_check_lines(metrics["self_check"])
    summary = metrics["summary"]
    keys = ["scenarios", "steps", "merged", "recorded_merged", "collisions", "at_fault", "not_at_fault", "off_road",
            "failsafe_steps", "slack_steps", "solver_failures", "solve_median_ms", "solve_p95_ms", "plan_median_ms",
            "plan_p95_ms", "min_clearance_m"]
    out += [table_row(["forecaster", *keys]), "|" + "---|" * (len(keys) + 1)]
    for row in summary:
        out.append(table_row([row["forecaster"], *(_fmt(row[k], 1) if isinstance(row[k], float) else str(row[k])
                                                   for k in keys)]))
    merges = metrics["merges_by_density"]
    head = ["main lane 1 density", "scenarios", "recorded drivers merged", *(f"EV merged ({n})" for n in names)]
    out += ["", "Merges within the scenario's steps, per density stratum of main lane 1 at the start:", "",
            table_row(head), "|" + "---|" * len(head)]
    for row in merges:
        out.append(table_row([row["stratum"], str(row["scenarios"]), str(row["recorded_merged"]),
                              *(str(row[f"merged_{n}"]) for n in names)]))
    return "\n".join(out) + "\n"


def _paired_labels() -> tuple[tuple[str, str], ...]:
    return PAIRED_METRICS


def _self_check_lines(check: dict[str, Any]) -> list[str]:
    """The self-check's two tables: per forecast of known quality, and per neighbouring pair."""
    verdict = ("ranked and separated" if check["separated"] else "ranked, not separated" if check["ranked"]
               else "**not ranked**")
    profiles = ", ".join(f"{n} {v[0]:.2f} / {v[1]:.2f} m" for n, v in check["error_profiles_at_5s_m"].items())
    out = [f"Self-check (replay world): GT, then GT displaced as POVL and as CV err (error profiles at 5 s "
           f"along / across: {profiles}); "
           f"{' < '.join(check['order'])} expected on {' and '.join(check['ranked_by'])}: {verdict}.", "",
           table_row(["forecaster", "scenarios", *SELF_CHECK_METRICS]), "|" + "---|" * (2 + len(SELF_CHECK_METRICS))]
    for row in check["rows"]:
        out.append(table_row([row["forecaster"], str(row["scenarios"]),
                              *(_estimate(row, m, 3) for m in SELF_CHECK_METRICS)]))
    out += ["", table_row(["pair", *SELF_CHECK_METRICS]), "|" + "---|" * (1 + len(SELF_CHECK_METRICS))]
    for step in check["steps"]:
        out.append(table_row([step["pair"], *(_interval(step[m]) for m in SELF_CHECK_METRICS)]))
    return [*out, ""]
