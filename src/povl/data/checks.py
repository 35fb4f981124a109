"""Schema checks for levelX CSVs; every failure is one line naming file, line and column.

Line numbers are those of the CSV file (the header is line 1, the first data row line 2).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from povl.errors import RecordingError

POSITION_MARGIN_M = 1000.0  # how far [m] a vehicle may be outside the road's extent before it is an error


def fail(path: Path, message: str, row: int | None = None, column: str | None = None) -> RecordingError:
    """A :class:`RecordingError` for ``path`` at data row ``row`` (0-based) and ``column``."""
    where = []
    if row is not None:
        where.append(f"line {row + 2}")
    if column is not None:
        where.append(f"column '{column}'")
    location = f" ({', '.join(where)})" if where else ""
    return RecordingError(f"{path}{location}: {message}")


def read_csv(path: Path) -> pd.DataFrame:
    """Read a levelX CSV; a missing, empty or malformed file raises :class:`RecordingError`."""
    if not path.is_file():
        raise RecordingError(f"{path}: file not found")
    if path.stat().st_size == 0:
        raise fail(path, "file is empty")
    try:
        df = pd.read_csv(path, engine="pyarrow")
    except (pa.ArrowInvalid, ValueError, UnicodeDecodeError) as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise fail(path, f"malformed CSV: {first_line}") from None
    if df.empty:
        raise fail(path, "no data rows")
    return df


def require_columns(df: pd.DataFrame, columns: Iterable[str], path: Path) -> None:
    """Every column in ``columns`` must be present."""
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise fail(path, f"missing column(s) {', '.join(repr(c) for c in missing)}")


def numeric(df: pd.DataFrame, columns: Iterable[str], path: Path, integer: bool = False) -> None:
    """Convert ``columns`` in place to finite numbers (integers if ``integer``) or fail at the first bad row."""
    for column in columns:
        raw = df[column]
        if pd.api.types.is_numeric_dtype(raw) and not pd.api.types.is_bool_dtype(raw):
            values = raw
        else:
            values = pd.to_numeric(raw, errors="coerce")
            bad_text = values.isna().to_numpy() & raw.notna().to_numpy()
            if bad_text.any():
                row = int(np.argmax(bad_text))
                raise fail(path, f"not a number: {str(raw.iloc[row])[:40]!r}", row, column)
        arr = values.to_numpy(dtype=np.float64, na_value=np.nan)
        if not np.isfinite(arr).all():
            row = int(np.argmax(~np.isfinite(arr)))
            kind = "missing or NaN value" if np.isnan(arr[row]) else "infinite value"
            raise fail(path, kind, row, column)
        if integer:
            if not np.array_equal(arr, np.round(arr)):
                row = int(np.argmax(arr != np.round(arr)))
                raise fail(path, f"not an integer: {arr[row]!r}", row, column)
            df[column] = arr.astype(np.int64)
        else:
            df[column] = arr


def first_of_multi(df: pd.DataFrame, column: str, path: Path) -> np.ndarray:
    """First value of a ``;``-separated multi-valued integer column (e.g. exiD ``laneletId``)."""
    raw = df[column]
    if pd.api.types.is_numeric_dtype(raw):
        tmp = pd.DataFrame({column: raw})
    else:
        text = pa.array(raw.astype(object).to_numpy(), type=pa.string(), from_pandas=True)
        first = pc.utf8_trim_whitespace(pc.list_element(pc.split_pattern(text, ";", max_splits=1), 0))
        tmp = pd.DataFrame({column: first.to_pandas()})
    numeric(tmp, [column], path, integer=True)
    return tmp[column].to_numpy()


def unique_track_frames(df: pd.DataFrame, track: str, frame: str, path: Path) -> None:
    """No duplicate ``(track, frame)`` rows; rows may come in any order (the readers sort them)."""
    dup = df.duplicated(subset=[track, frame], keep="first").to_numpy()
    if dup.any():
        row = int(np.argmax(dup))
        raise fail(path, f"duplicate row for {track} {df[track].iloc[row]}, {frame} {df[frame].iloc[row]}", row)


def tracks_in_meta(track_ids: np.ndarray, meta_ids: np.ndarray, path: Path, column: str) -> None:
    """Every track id of the tracks file must appear in the meta file."""
    known = np.isin(track_ids, meta_ids)
    if not known.all():
        row = int(np.argmax(~known))
        raise fail(path, f"track {track_ids[row]} is not in the tracks meta file", row, column)


def meta_in_tracks(
    meta_ids: np.ndarray, track_ids: np.ndarray, meta_path: Path, column: str, tracks_path: Path
) -> None:
    """Every track of the meta file ``meta_path`` must have at least one row in ``tracks_path``."""
    present = np.isin(meta_ids, track_ids)
    if not present.all():
        row = int(np.argmax(~present))
        raise fail(meta_path, f"track {meta_ids[row]} has no rows in {tracks_path.name}", row, column)


def positive(df: pd.DataFrame, columns: Mapping[str, str], path: Path) -> None:
    """Every value of each column must be above zero; ``columns`` maps a column to what it measures."""
    for column, what in columns.items():
        values = df[column].to_numpy()
        bad = ~(values > 0)
        if bad.any():
            row = int(np.argmax(bad))
            raise fail(path, f"{what} must be positive, got {values[row]:g}", row, column)


def near_extent(
    values: np.ndarray, extent: tuple[float, float], path: Path, column: str, what: str,
    margin: float = POSITION_MARGIN_M,
) -> None:
    """Every position [m] must lie within ``extent`` (low, high) [m] enlarged by ``margin`` [m] on each side.

    ``what`` names the extent in the message, e.g. ``"the map's extent in x"``.
    """
    low, high = extent
    outside = (values < low - margin) | (values > high + margin)
    if outside.any():
        row = int(np.argmax(outside))
        raise fail(
            path, f"position {values[row]:g} m is more than {margin:g} m outside {what} ({low:.1f} to {high:.1f} m)",
            row, column,
        )
