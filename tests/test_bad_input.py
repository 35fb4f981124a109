"""Bad input gets one clear line naming file (row, column), exit status 2, no traceback, no output."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pytest

from povl.data import Recording, read_recording
from povl.data.exid import map_extent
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


def assert_same_recording(a: Recording, b: Recording) -> None:
    pd.testing.assert_frame_equal(a.tracks, b.tracks)
    pd.testing.assert_frame_equal(a.track_meta, b.track_meta)


def test_rows_out_of_order_are_sorted(dataset: Path) -> None:
    in_order = read_recording(tracks_csv(dataset))

    def swap(df: pd.DataFrame) -> pd.DataFrame:
        df.iloc[[5, 6]] = df.iloc[[6, 5]].to_numpy()
        return df

    rewrite(tracks_csv(dataset), swap)
    assert_same_recording(read_recording(tracks_csv(dataset)), in_order)
    rewrite(tracks_csv(dataset), lambda df: df.sample(frac=1.0, random_state=0))
    assert_same_recording(read_recording(tracks_csv(dataset)), in_order)


def test_track_missing_from_tracks_meta(dataset: Path, tmp_path: Path) -> None:
    meta = dataset / "data" / f"{RECORDING:02d}_tracksMeta.csv"
    rewrite(meta, lambda df: df[df["trackId"] != "4"])
    assert_clean_failure(tracks_csv(dataset), tmp_path, "track 4 is not in the tracks meta file")


def test_track_of_tracks_meta_without_rows(dataset: Path, tmp_path: Path) -> None:
    rewrite(tracks_csv(dataset), lambda df: df[df["trackId"] != "4"])
    assert_clean_failure(tracks_csv(dataset), tmp_path, "03_tracksMeta.csv", "track 4 has no rows in 03_tracks.csv",
                         "column 'trackId'")


@pytest.mark.parametrize("file", ["tracks", "tracksMeta"])
@pytest.mark.parametrize(("column", "value"), [("length", "0"), ("width", "-1.8")])
def test_vehicle_size_not_positive(dataset: Path, tmp_path: Path, file: str, column: str, value: str) -> None:
    def put(df: pd.DataFrame) -> pd.DataFrame:
        df.loc[3, column] = value
        return df

    rewrite(dataset / "data" / f"{RECORDING:02d}_{file}.csv", put)
    assert_clean_failure(tracks_csv(dataset), tmp_path, f"03_{file}.csv", "line 5", f"column '{column}'",
                         f"vehicle {column} must be positive")


@pytest.mark.parametrize(("column", "value"), [("xCenter", "1e12"), ("yCenter", "-5000")])
def test_position_far_outside_the_map(dataset: Path, tmp_path: Path, column: str, value: str) -> None:
    def put(df: pd.DataFrame) -> pd.DataFrame:
        df.loc[30, column] = value
        return df

    rewrite(tracks_csv(dataset), put)
    assert_clean_failure(tracks_csv(dataset), tmp_path, "03_tracks.csv", "line 32", f"column '{column}'",
                         "more than 1000 m outside the extent", ".osm")


def test_position_just_outside_the_map_is_accepted(dataset: Path) -> None:
    x_extent, _ = map_extent(read_recording(tracks_csv(dataset)).road.lanelet_map)

    def put(df: pd.DataFrame) -> pd.DataFrame:
        df.loc[30, "xCenter"] = f"{x_extent[1] + 900.0:.3f}"
        return df

    rewrite(tracks_csv(dataset), put)
    assert read_recording(tracks_csv(dataset)).tracks["x"].max() == pytest.approx(x_extent[1] + 900.0)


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


def highd_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "highd"
    folder.mkdir()
    write_highd(folder)
    return folder


@pytest.mark.parametrize(("row", "column", "value"), [(1, "y", "-2000"), (3, "y", "1e9"), (4, "x", "1e12")])
def test_highd_position_far_off_the_road(tmp_path: Path, row: int, column: str, value: str) -> None:
    tracks = highd_folder(tmp_path) / "01_tracks.csv"

    def put(df: pd.DataFrame) -> pd.DataFrame:
        df.loc[row, column] = value
        return df

    rewrite(tracks, put)
    assert_clean_failure(tracks, tmp_path, "01_tracks.csv", f"line {row + 2}", f"column '{column}'",
                         "more than 1000 m outside")


@pytest.mark.parametrize("file", ["tracks", "tracksMeta"])
@pytest.mark.parametrize("column", ["width", "height"])
def test_highd_box_size_not_positive(tmp_path: Path, file: str, column: str) -> None:
    folder = highd_folder(tmp_path)

    def put(df: pd.DataFrame) -> pd.DataFrame:
        df.loc[1, column] = "0.00"
        return df

    rewrite(folder / f"01_{file}.csv", put)
    assert_clean_failure(folder / "01_tracks.csv", tmp_path, f"01_{file}.csv", "line 3", f"column '{column}'",
                         "must be positive")


def test_highd_meta_track_without_rows(tmp_path: Path) -> None:
    tracks = highd_folder(tmp_path) / "01_tracks.csv"
    rewrite(tracks, lambda df: df[df["id"] != "2"])
    assert_clean_failure(tracks, tmp_path, "01_tracksMeta.csv", "line 3", "track 2 has no rows in 01_tracks.csv")


def test_highd_rows_out_of_order_are_sorted(tmp_path: Path) -> None:
    tracks = highd_folder(tmp_path) / "01_tracks.csv"
    in_order = read_recording(tracks)
    rewrite(tracks, lambda df: df.iloc[::-1])
    assert_same_recording(read_recording(tracks), in_order)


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


@pytest.mark.parametrize("where", ["proc", "under_a_file"])
def test_output_location_that_cannot_be_written(dataset: Path, tmp_path: Path, where: str) -> None:
    """An output where no file can be made (a virtual file system, a path through a regular file)
    gets the one-line error and exit 2, from the atomic writer and from the ONNX export alike."""
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    base = Path("/proc") if where == "proc" else blocker
    tracks = tracks_csv(dataset)
    for args in (("inspect", str(tracks), "--json", str(base / "summary.json")),
                 ("export", "checkpoints/small", "--out", str(base / "model.onnx"))):
        proc = run_povl(*args)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and "cannot write here" in lines[0], proc.stderr
