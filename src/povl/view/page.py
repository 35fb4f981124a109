"""The self-contained viewer page: one HTML file with its data, script and style inline (works offline)."""

from __future__ import annotations

import html
import json
from importlib import resources
from typing import Any

TEMPLATE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>
{css}
</style>
</head>
<body>
<div id="controls">
  <span id="title">{title}</span>
  <button id="play" type="button">play</button>
  <input id="seek" type="range" min="0" max="0" value="0" aria-label="seek">
  <span id="frame-label"></span>
  <label>speed <select id="speed">
    <option value="0.25">0.25×</option><option value="0.5">0.5×</option><option value="1" selected>1×</option>
    <option value="2">2×</option><option value="4">4×</option><option value="8">8×</option></select></label>
  <label><input id="follow" type="checkbox"> follow the selected vehicle</label>
  <span id="layers"></span>
  <label><input id="sigma1" type="checkbox" checked> 1σ</label>
  <label><input id="sigma2" type="checkbox" checked> 2σ</label>
  <label>plan <select id="plan"><option value="-1">none</option></select></label>
</div>
<canvas id="view"></canvas>
<div id="info"></div>
<script id="povl-data" type="application/json">{data}</script>
<script>
{js}
</script>
</body>
</html>
"""


def _static(name: str) -> str:
    return resources.files("povl.view").joinpath("static", name).read_text(encoding="utf-8")


def render_page(payload: dict[str, Any], title: str) -> str:
    """The page for ``payload`` (meta, road, vehicles, forecasts, plans; see :mod:`povl.view.data`)."""
    # "</" cannot end the JSON's script element early: every "<" is escaped
    data = json.dumps(payload, separators=(",", ":"), allow_nan=False).replace("<", "\\u003c")
    return TEMPLATE.format(title=html.escape(title), css=_static("viewer.css"), js=_static("viewer.js"), data=data)
