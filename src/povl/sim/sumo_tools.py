"""Locating and running the Eclipse SUMO binaries shipped by the ``eclipse-sumo`` wheel."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

from povl.errors import SimulationError


def sumo_binary(name: str) -> str:
    """Absolute path of a SUMO binary (``sumo``, ``netconvert``), from the wheel or ``SUMO_HOME``."""
    candidates: list[Path] = []
    try:
        import sumo  # the eclipse-sumo wheel

        candidates.append(Path(sumo.SUMO_HOME) / "bin" / name)
    except ImportError:
        pass
    if os.environ.get("SUMO_HOME"):
        candidates.append(Path(os.environ["SUMO_HOME"]) / "bin" / name)
    for path in candidates:
        if path.exists():
            return str(path)
    found = shutil.which(name)
    if found:
        return found
    raise SimulationError(f"cannot find the SUMO binary '{name}' (install eclipse-sumo)")


def run_sumo_tool(name: str, args: list[str], cwd: Path) -> None:
    """Run a SUMO binary; raise :class:`SimulationError` with its last message on failure."""
    proc = subprocess.run(
        [sumo_binary(name), *args], cwd=cwd, capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        lines = [line for line in (proc.stderr or proc.stdout).splitlines() if line.strip()]
        last = lines[-1] if lines else f"exit status {proc.returncode}"
        raise SimulationError(f"{name} failed: {last}")
