"""``povl sites``: derive, print, draw and write the site file of a lanelet2 map; errors name what is wrong."""

from __future__ import annotations

import json
from pathlib import Path

import lanelet2
import pytest
import yaml

from povl.data.lanelet_io import local_projector
from povl.road import site_lanelets_from_description
from tests.conftest import run_povl
from tests.lanelet_maps import UTM_ORIGIN, MapCase, ambiguous, weaving_exit_two_entries


def _write(case: MapCase, path: Path) -> Path:
    lanelet2.io.write(str(path), case.lanelet_map, local_projector(*UTM_ORIGIN))
    return path


@pytest.fixture(scope="module")
def weaving_map(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, MapCase]:
    case = weaving_exit_two_entries()
    return _write(case, tmp_path_factory.mktemp("sites") / "4_interchange.osm"), case


def test_sites_prints_draws_and_writes_an_editable_site_file(weaving_map, tmp_path: Path) -> None:
    map_path, case = weaving_map
    site_file, png = tmp_path / "site.yaml", tmp_path / "roles.png"
    result = run_povl("sites", str(map_path), "--write", str(site_file), "--png", str(png), "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    (carriageway,) = summary["carriageways"]
    assert carriageway["main_lanes"] == 3
    assert [r["kind"] for r in carriageway["ramps"]] == ["entry", "weaving", "exit", "entry"]
    assert [r["name"] for r in carriageway["ramps"]] == ["entry-1", "weaving-1", "exit-1", "entry-2"]
    weaving = carriageway["ramps"][1]
    assert weaving["slip_road_m"] > 100 and weaving["exit_road_m"] > 100 and 380 < weaving["lane_m"] < 420
    assert summary["unmodelled_lanelets"] == []
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    text = site_file.read_text(encoding="utf-8")
    assert text.startswith("# povl site file for 4_interchange.osm")
    assert site_lanelets_from_description(yaml.safe_load(text)) == case.truth

    # the plain-text summary names every ramp; the edited file is checked against the map
    plain = run_povl("sites", str(map_path), "--site", str(site_file), "--png", str(tmp_path / "check.png"))
    assert plain.returncode == 0, plain.stderr
    for name in ("entry-1", "weaving-1", "exit-1", "entry-2"):
        assert name in plain.stdout


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s["carriageways"][0]["ramps"][1].update(kind="merge"), "carriageways[0].ramps[1].kind"),
        (lambda s: s["carriageways"][0]["ramps"][0].update(exit_road=[1]), "carriageways[0].ramps[0].exit_road"),
        (lambda s: s["carriageways"][0]["ramps"][0].update(colour="red"), "carriageways[0].ramps[0].colour"),
        (lambda s: s["carriageways"][0]["main_lanes"][0].append(99_999), "lanelet 99999"),
        (lambda s: s["carriageways"][0]["main_lanes"][1].append(s["carriageways"][0]["main_lanes"][0][0]),
         "two roles"),
        (lambda s: s.update(schema_version=7), "schema_version 7"),
    ],
    ids=["unknown-kind", "entry-with-exit-road", "unknown-key", "lanelet-not-in-map", "lanelet-twice", "version"],
)
def test_a_bad_site_file_names_the_offending_key_or_lanelet(weaving_map, tmp_path: Path, edit, message) -> None:
    map_path, case = weaving_map
    site = case.truth.to_json()
    edit(site)
    site_file = tmp_path / "bad.yaml"
    site_file.write_text(yaml.safe_dump(site), encoding="utf-8")
    result = run_povl("sites", str(map_path), "--site", str(site_file), "--png", str(tmp_path / "x.png"))
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert message in result.stderr and str(site_file) in result.stderr
    assert not (tmp_path / "x.png").exists()


def test_an_ambiguous_map_says_which_command_to_run_and_leaves_a_skeleton(tmp_path: Path) -> None:
    case = ambiguous()
    map_path = _write(case, tmp_path / "9_roads.osm")
    site_file, png = tmp_path / "skeleton.yaml", tmp_path / "ids.png"
    result = run_povl("sites", str(map_path), "--write", str(site_file), "--png", str(png))
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "povl sites" in result.stderr
    skeleton = site_file.read_text(encoding="utf-8")
    assert yaml.safe_load(skeleton)["schema_version"] == 2
    for lanelet in case.lanelet_map.laneletLayer:
        assert str(lanelet.id) in skeleton
    assert png.is_file()


def test_a_map_that_is_not_a_lanelet2_file_is_one_line(tmp_path: Path) -> None:
    broken = tmp_path / "broken.osm"
    broken.write_text("<osm><node id='1' lat='50.0'", encoding="utf-8")
    result = run_povl("sites", str(broken), "--write", str(tmp_path / "s.yaml"))
    assert result.returncode == 2 and result.stderr.count("\n") == 1
    assert not (tmp_path / "s.yaml").exists()


def test_prepare_with_a_broken_site_file_names_it_and_writes_nothing(ramp_dataset: Path, tmp_path: Path) -> None:
    import shutil

    data = tmp_path / "dataset"
    (data / "data").mkdir(parents=True)
    for name in ("01_tracks.csv", "01_tracksMeta.csv", "01_recordingMeta.csv"):
        shutil.copy(ramp_dataset / "data" / name, data / "data" / name)
    shutil.copytree(ramp_dataset / "maps", data / "maps")
    (site_file,) = (data / "maps" / "sites").glob("4_*.yaml")
    site = yaml.safe_load(site_file.read_text(encoding="utf-8"))
    site["carriageways"][0]["ramps"][0]["kind"] = "merge"
    site_file.write_text(yaml.safe_dump(site), encoding="utf-8")
    (data / "splits.yaml").write_text("train: [1]\n")
    out = tmp_path / "prepared"
    result = run_povl("prepare", "--data", str(data), "--out", str(out), "--splits", str(data / "splits.yaml"),
                      "--workers", "1")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    (error,) = [line for line in result.stderr.replace("\r", "\n").splitlines() if "error:" in line]
    assert str(site_file.name) in error and "carriageways[0].ramps[0].kind" in error
    assert not (out / "manifest.json").exists()
