"""The study's per-scenario results on disk, keyed by its settings, so that a rerun resumes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from povl.atomic import config_hash, write_text_atomic
from povl.closed_loop.scenarios import Scenario


class ResultStore:
    """Per-scenario results on disk (JSON), keyed by the study's settings: a rerun with the same
    settings reads what is there and runs the rest."""

    def __init__(self, folder: Path, settings: dict[str, Any]) -> None:
        self.folder = folder
        self.key = config_hash(settings)

    def _path(self, s: Scenario) -> Path:
        return self.folder / f"r{s.recording_id}_k{s.road_key}_t{s.track_id}_s{s.start_step}.json"

    def load(self, scenario: Scenario) -> list[dict[str, Any]] | None:
        """The scenario's stored results, or ``None`` (none, other settings, or unreadable)."""
        try:
            payload = json.loads(self._path(scenario).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if payload.get("key") != self.key:
            return None
        return [{k: np.asarray(v) if isinstance(v, list) else v for k, v in r.items()} for r in payload["results"]]

    def save(self, scenario: Scenario, results: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """Store a scenario's results (atomically) and return them."""
        self.folder.mkdir(parents=True, exist_ok=True)
        plain = [{k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in r.items()} for r in results]
        write_text_atomic(self._path(scenario), json.dumps({"key": self.key, "results": plain}))
        return results
