"""The machine a benchmark ran on, for its JSON: numbers differ across CPU families."""

from __future__ import annotations

import os
import platform
import subprocess


def cpu_model() -> str:
    """The CPU model name as ``lscpu`` prints it (``platform.processor()`` where lscpu is missing)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return platform.processor() or "unknown"


def machine() -> dict[str, object]:
    """CPU model and the cores this process may use."""
    return {"cpu": cpu_model(), "cores": len(os.sched_getaffinity(0))}
