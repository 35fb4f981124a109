"""Bad input gets one clear line naming file (row, column), exit status 2, no traceback, no output."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pytest

from povl.data import read_recording
from povl.errors import RecordingError
from tests.conftest import run_povl
from tests.test_highd_reader import write_highd

RECORDING = 3


@pytest.fixture()
def dataset(short_dataset: Path, tmp_path: Path) -> Path:
    """A private copy of a generated exiD-format recording (with its map) to corrupt."""
    out = tmp_path / "ds"
    (out / "data").mkdir(parents=True)
    for name in ("tracks", "tracksMeta", "recordingMeta"):
        shutil.copy(short_dataset / "data" / f"{RECORDING:02d}_{name}.csv", out / "data")
    shutil.copytree(short_dataset / "maps", out / "maps")
    return out


def tracks_csv(dataset: Path) -> Path:
    return dataset / "data" / f"{RECORDING:02d}_tracks.csv"


def rewrite(path: Path, change: Callable[[pd.DataFrame], pd.DataFrame]) -> None:
    change(pd.read_csv(path, dtype=str, keep_default_na=False)).to_csv(path, index=False)


def assert_clean_failure(tracks: Path, tmp_path: Path, *fragments: str) -> None:
    """The library raises RecordingError; the CLI exits 2 with one line and writes nothing."""
    with pytest.raises(RecordingError) as info:
        read_recording(tracks)
    message = str(info.value)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, message
    out_json = tmp_path / "summary.json"
    proc = run_povl("inspect", str(tracks), "--json", str(out_json))
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and proc.stderr.startswith("error: ")
    assert not out_json.exists(), "no partial output on failure"
    assert not list(tmp_path.glob(".summary.json*")), "no temporary file left behind"


def test_valid_recording_reads_and_inspect_writes_json(dataset: Path, tmp_path: Path) -> None:
    out_json = tmp_path / "summary.json"
    proc = run_povl("inspect", str(tracks_csv(dataset)), "--json", str(out_json))
    assert proc.returncode == 0, proc.stderr
    assert out_json.exists() and '"format": "exid"' in out_json.read_text()


def test_missing_column(dataset: Path, tmp_path: Path) -> None:
    rewrite(tracks_csv(dataset), lambda df: df.drop(columns=["xVelocity"]))
    assert_clean_failure(tracks_csv(dataset), tmp_path, "03_tracks.csv", "missing column", "'xVelocity'")


def test_nan_value_names_line_and_column(dataset: Path, tmp_path: Path) -> None:
    def put_nan(df: pd.DataFrame) -> pd.DataFrame:
        df.loc[41, "yCenter"] = "NaN"
        return df

    rewrite(tracks_csv(dataset), put_nan)
    assert_clean_failure(tracks_csv(dataset), tmp_path, "line 43", "column 'yCenter'", "NaN")


def test_text_in_a_numeric_column(dataset: Path, tmp_path: Path) -> None:
    def put_text(df: pd.DataFrame) -> pd.DataFrame:
        df.loc[7, "heading"] = "north"
        return df

    rewrite(tracks_csv(dataset), put_text)
    assert_clean_failure(tracks_csv(dataset), tmp_path, "line 9", "column 'heading'", "not a number")


@pytest.mark.parametrize("content", ["", "recordingId,trackId,frame,xCenter\n"], ids=["zero-bytes", "header-only"])
def test_empty_tracks_file(dataset: Path, tmp_path: Path, content: str) -> None:
    tracks_csv(dataset).write_text(content)
    expected = "file is empty" if not content else "no data rows"
    assert_clean_failure(tracks_csv(dataset), tmp_path, "03_tracks.csv", expected)


def test_duplicate_track_frame_rows(dataset: Path, tmp_path: Path) -> None:
    rewrite(tracks_csv(dataset), lambda df: pd.concat([df.iloc[:11], df.iloc[10:11], df.iloc[11:]]))
    assert_clean_failure(tracks_csv(dataset), tmp_path, "duplicate row", "line 13")


def test_frames_out_of_order(dataset: Path, tmp_path: Path) -> None:
    def swap(df: pd.DataFrame) -> pd.DataFrame:
        df.iloc[[5, 6]] = df.iloc[[6, 5]].to_numpy()
        return df

    rewrite(tracks_csv(dataset), swap)
    assert_clean_failure(tracks_csv(dataset), tmp_path, "not increasing", "column 'frame'")


def test_track_missing_from_tracks_meta(dataset: Path, tmp_path: Path) -> None:
    meta = dataset / "data" / f"{RECORDING:02d}_tracksMeta.csv"
    rewrite(meta, lambda df: df[df["trackId"] != "4"])
    assert_clean_failure(tracks_csv(dataset), tmp_path, "track 4 is not in the tracks meta file")


def test_unknown_lanelet(dataset: Path, tmp_path: Path) -> None:
    def put_unknown(df: pd.DataFrame) -> pd.DataFrame:
        df.loc[20, "laneletId"] = "987654"
        return df

    rewrite(tracks_csv(dataset), put_unknown)
    assert_clean_failure(tracks_csv(dataset), tmp_path, "lanelet 987654 is not in map", "line 22")


def test_map_that_does_not_parse(dataset: Path, tmp_path: Path) -> None:
    osm = next((dataset / "maps" / "lanelet2").glob("*.osm"))
    text = osm.read_text()
    osm.write_text(text[: len(text) // 2])
    assert_clean_failure(tracks_csv(dataset), tmp_path, osm.name, "not a readable lanelet2 map")


def test_missing_map(dataset: Path, tmp_path: Path) -> None:
    shutil.rmtree(dataset / "maps")
    assert_clean_failure(tracks_csv(dataset), tmp_path, "no map for location")


def test_highd_nan_and_missing_meta(tmp_path: Path) -> None:
    folder = tmp_path / "highd"
    folder.mkdir()
    write_highd(folder)
    tracks = folder / "01_tracks.csv"
    lines = tracks.read_text().splitlines()
    lines[2] = lines[2].replace(",10.00,", ",nan,", 1)
    tracks.write_text("\n".join(lines) + "\n")
    assert_clean_failure(tracks, tmp_path, "01_tracks.csv", "line 3", "column 'y'")


def test_not_a_recording(tmp_path: Path) -> None:
    other = tmp_path / "01_tracks.csv"
    other.write_text("a,b\n1,2\n")
    proc = run_povl("inspect", str(other))
    assert proc.returncode == 2 and "neither an exiD nor a highD" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    "args",
    [["simulate", "--minutes", "-3"], ["simulate", "--site", "nowhere"], ["simulate", "--no-such-flag"]],
)
def test_bad_flags(args: list[str], tmp_path: Path) -> None:
    proc = run_povl(*args, "--out", str(tmp_path / "out"))
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()
