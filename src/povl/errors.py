"""Errors that reach the user as one clear line (the CLI exits with status 2 on them)."""

from __future__ import annotations


class PovlInputError(ValueError):
    """Bad user input: a malformed file, a missing column, an unusable map or flag.

    The message is a single line that names the file (and row and column where there is one).
    """


class RecordingError(PovlInputError):
    """A recording (tracks CSV, meta CSV or map) that cannot be read or fails validation."""


class OutputLocationError(PovlInputError):
    """An output that cannot be written where it was asked for (no such folder, no permission, a
    read-only or virtual file system)."""

    def __init__(self, target: object, cause: OSError) -> None:
        super().__init__(f"{target}: cannot write here ({cause.strerror or cause})")


class SimulationError(RuntimeError):
    """SUMO or netconvert failed while generating a recording."""
