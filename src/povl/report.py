"""The demo's report: stage timings, the prediction table, the planning tables and every figure.

``report.md`` links the figures in the run folder; ``report.html`` is self-contained (figures
embedded as base64 PNG), so it can be mailed or archived on its own.
"""

from __future__ import annotations

import base64
import html
import json
import re
from pathlib import Path
from typing import Any

from povl.atomic import write_text_atomic
from povl.study.markdown import split_row

FIGURES = (
    ("evaluation/rmse_vs_horizon.png", "Prediction RMSE against horizon (test split)"),
    ("evaluation/rmse_vs_observation_length.png", "Prediction RMSE at 5 s against observed steps"),
    ("evaluation/examples.png", "Example predictions"),
    ("planning/figures/plan_scenario.png", "One merging scenario: EV plans, predictions and recorded futures"),
    ("planning/figures/plan_controls.png", "Control signals of that scenario, per forecaster"),
    ("planning/figures/potential_field.png", "The potential field at the scenario's start"),
)
REACTIVE_FIGURE = ("planning-sumo/figures/plan_scenario.png",
                   "One scenario in the SUMO world: the others' recorded futures (dashed) and where they went")


def _stage_table(log: list[dict[str, Any]]) -> str:
    lines = ["| stage | status | seconds |", "|---|---|---|"]
    lines += [f"| {s['stage']} | {s['status']} | {s['seconds']:.1f} |" for s in log]
    return "\n".join(lines)


def report_markdown(out: Path, log: list[dict[str, Any]], config: dict[str, Any]) -> str:
    """The report as Markdown (figures as links relative to ``out``)."""
    parts = [
        "# povl demo report", "",
        "Default benchmark (SUMO, exiD format) unless a dataset was given; configuration: "
        + ", ".join(f"`{k}={v}`" for k, v in config.items() if v is not None) + ".", "",
        "## Stages", "", "Seconds are those of the run that did the work ('reused': an earlier run).", "",
        _stage_table(log), "",
        "## Trajectory prediction (test split)", "",
        (out / "evaluation" / "table.md").read_text(encoding="utf-8").strip(), "",
        "## Merging with the MPC planner (Table II layout)", "",
        (out / "planning" / "table.md").read_text(encoding="utf-8").strip(), "",
    ]
    reactive = out / "planning-sumo" / "table.md"
    if reactive.is_file():
        parts += ["## Merging among reacting drivers (SUMO world)", "",
                  "SUMO's drivers, co-simulated with the EV, react to it (no GT: their recorded futures are not "
                  "theirs any more).", "", reactive.read_text(encoding="utf-8").strip(), ""]
    index = out / "views" / "index.json"
    pages = json.loads(index.read_text(encoding="utf-8"))["views"] if index.is_file() else []
    if pages:
        parts += ["## Views", "", "Open in a browser (they work offline): the recording moving, the model's forecasts "
                  "and the planning scenarios step by step.", ""]
        parts += [f"- [{page}]({page})" for page in pages] + [""]
    parts += ["## Figures", ""]
    figures = [*FIGURES, *([REACTIVE_FIGURE] if (out / REACTIVE_FIGURE[0]).is_file() else [])]
    for rel, caption in figures:
        parts += [f"### {caption}", "", f"![{caption}]({rel})", ""]
    return "\n".join(parts)


def _inline(text: str) -> str:
    escaped = html.escape(text)
    escaped = re.sub(r"`([^`]+)`", r"<code>\1</code>", escaped)
    escaped = re.sub(r"\[([^\]]+)\]\(([^)\s]+)\)", r'<a href="\2">\1</a>', escaped)  # links, relative to the report
    return re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", escaped)


def markdown_to_html(markdown: str, out: Path) -> str:
    """The subset of Markdown the report uses (headings, paragraphs, list items, links, pipe tables,
    images) as HTML."""
    body: list[str] = []
    table: list[list[str]] = []

    def flush() -> None:
        if table:
            head, rows = table[0], [r for r in table[1:] if not all(set(c) <= set("-: ") for c in r)]
            body.append("<table><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in head) + "</tr>"
                        + "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in rows)
                        + "</table>")
            table.clear()

    for line in markdown.splitlines():
        if line.startswith("|"):
            table.append(split_row(line))
            continue
        flush()
        image = re.fullmatch(r"!\[(.*)\]\((.*)\)", line.strip())
        if image:
            data = base64.b64encode((out / image.group(2)).read_bytes()).decode("ascii")
            body.append(f'<img alt="{html.escape(image.group(1))}" src="data:image/png;base64,{data}">')
        elif line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            body.append(f"<h{level}>{_inline(line[level:].strip())}</h{level}>")
        elif line.startswith("- "):
            body.append(f"<p>&bull; {_inline(line[2:])}</p>")
        elif line.strip():
            body.append(f"<p>{_inline(line)}</p>")
    flush()
    style = ("body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse;margin:1em 0;font-size:90%}"
             "td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}img{max-width:100%}")
    return (f"<!DOCTYPE html>\n<html><head><meta charset='utf-8'><title>povl demo report</title>"
            f"<style>{style}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")


def write_report(out: Path, log: list[dict[str, Any]], config: dict[str, Any]) -> Path:
    """Write ``report.md`` and the self-contained ``report.html`` into ``out``; return the HTML's path."""
    markdown = report_markdown(out, log, config)
    write_text_atomic(out / "report.md", markdown)
    target = out / "report.html"
    write_text_atomic(target, markdown_to_html(markdown, out))
    return target
