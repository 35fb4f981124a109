"""``povl view``: the page opens from file:// in a real headless Chromium and draws what the data says."""

from __future__ import annotations

import io
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from povl.closed_loop.forecasters import GroundTruthForecaster, ModelForecaster
from povl.closed_loop.log_archive import write_log
from povl.closed_loop.scenario_runner import ClosedLoop, ClosedLoopParams
from povl.closed_loop.scenarios import find_merge_scenarios, load_scene
from povl.data import read_recording
from povl.features import FeatureConfig, open_prepared
from povl.models import KinematicPredictor
from povl.view import build_view
from tests.conftest import run_povl

CHROMEDRIVER = shutil.which("chromedriver")


def _hex(colour: str) -> np.ndarray:
    return np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)])


@pytest.fixture(scope="module")
def recording_file(short_prepared: Path) -> Path:
    manifest, _ = open_prepared(short_prepared)
    return Path(next(r for r in manifest["recordings"] if r["split"] == "test")["tracks_file"])


@pytest.fixture(scope="module")
def page(recording_file: Path, short_prepared: Path, small_checkpoint: Path, tmp_path_factory) -> Path:
    """A page with one model's forecasts (povl predict) and one planning scenario's log (GT and CV)."""
    out = tmp_path_factory.mktemp("view")
    forecasts = out / "forecasts.parquet"
    done = run_povl("predict", str(recording_file), "--model", str(small_checkpoint), "--out", str(forecasts))
    assert done.returncode == 0, done.stderr[-2000:]
    manifest, recordings = open_prepared(short_prepared)
    record = next(r for r in manifest["recordings"] if r["split"] == "test")
    scene = load_scene(next(r for r in recordings if r.recording_id == record["recording_id"]), record, 0.2)
    scenario = find_merge_scenarios(scene)[0]
    config = FeatureConfig()
    cv = KinematicPredictor("cv", 25, 0.2)
    loop = ClosedLoop(ClosedLoopParams(), config)
    traces = [loop.run(scene, scenario, f, record=True)
              for f in (GroundTruthForecaster(25), ModelForecaster(cv, config, fallback=cv))]
    log = write_log(out / "log", scene, scenario, traces)
    html = out / "view.html"
    summary = build_view(recording_file, html, [forecasts], [log])
    assert summary["forecast_layers"] == 1 and summary["plan_layers"] == 2
    return html


@pytest.fixture(scope="module")
def browser():
    if CHROMEDRIVER is None:
        if os.environ.get("CI"):
            pytest.fail("chromium-driver is not installed (.ci/run installs chromium and chromium-driver)")
        pytest.skip("chromium-driver is not installed")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    for argument in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1200,800",
                     "--force-device-scale-factor=1", "--disable-dev-shm-usage"):
        options.add_argument(argument)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    yield driver
    driver.quit()


def _open(browser, page: Path) -> None:
    browser.get(page.resolve().as_uri())
    deadline = time.monotonic() + 30
    while not browser.execute_script("return !!(window.povlView && window.povlView.ready)"):
        assert time.monotonic() < deadline, "the viewer never became ready"
        time.sleep(0.1)


def _screenshot(browser) -> np.ndarray:
    from PIL import Image

    time.sleep(0.2)
    return np.asarray(Image.open(io.BytesIO(browser.get_screenshot_as_png())).convert("RGB")).astype(int)


def _pixel(image: np.ndarray, xy: list[float]) -> np.ndarray:
    return image[round(xy[1]), round(xy[0])]


def _two_vehicles_in_a_lane(recording_file: Path, frame: int) -> list[tuple[np.ndarray, str]]:
    """Two vehicles of one lanelet at ``frame``, 15-60 m apart: their centres and classes."""
    recording = read_recording(recording_file)
    rows = recording.tracks[recording.tracks["frame"] == frame]
    classes = recording.track_meta.set_index("track_id")["vehicle_class"]
    for _, group in rows.groupby("lanelet_id"):
        xy = group[["x", "y"]].to_numpy()
        gaps = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
        pairs = np.argwhere((gaps > 15.0) & (gaps < 60.0))
        if len(pairs):
            i, j = pairs[0]
            return [(xy[k], str(classes[group["track_id"].iloc[k]])) for k in (i, j)]
    raise AssertionError("no two vehicles in one lanelet")


def test_the_page_opens_from_file_without_console_errors(browser, page: Path) -> None:
    _open(browser, page)
    assert browser.execute_script("return window.povlView.frameCount") > 100
    errors = [entry for entry in browser.get_log("browser") if entry["level"] in ("SEVERE", "ERROR")]
    assert errors == []
    assert "http" not in page.read_text().split("<script", 1)[0].lower().replace("http-equiv", "")


def test_vehicles_are_drawn_where_the_data_has_them_and_road_between_them(browser, page: Path,
                                                                          recording_file: Path) -> None:
    _open(browser, page)
    index = browser.execute_script("return Math.floor(window.povlView.frameCount / 2)")
    browser.execute_script(f"window.povlView.seek({index}); window.povlView.setForecasts(false);"
                           "window.povlView.setPlan(-1);")
    frame = browser.execute_script("return window.povlView.frame()")
    (a, class_a), (b, class_b) = _two_vehicles_in_a_lane(recording_file, frame)
    middle = 0.5 * (a + b)
    browser.execute_script(f"window.povlView.setView({middle[0]}, {middle[1]}, 8)")
    image = _screenshot(browser)
    colours = browser.execute_script("return window.povlView.colours")
    for xy, vehicle_class in ((a, class_a), (b, class_b)):
        expected = _hex(colours["classes"].get(vehicle_class, colours["other"]))
        pixel = _pixel(image, browser.execute_script(f"return window.povlView.toPage({xy[0]}, {xy[1]})"))
        assert np.abs(pixel - expected).max() <= 12, (vehicle_class, pixel)
    at = browser.execute_script(f"return window.povlView.toPage({middle[0]}, {middle[1]})")
    patch = image[int(at[1]) - 2:int(at[1]) + 3, int(at[0]) - 2:int(at[0]) + 3].reshape(-1, 3)
    road = [_hex(c) for c in colours["roles"].values()]
    on_road = [min(np.abs(p - r).max() for r in road) <= 12 for p in patch]
    assert np.mean(on_road) >= 0.6, patch


def test_the_forecast_toggle_changes_the_ellipse_pixels(browser, page: Path) -> None:
    _open(browser, page)
    index = browser.execute_script("return Math.floor(window.povlView.frameCount / 2)")
    browser.execute_script(f"window.povlView.seek({index}); window.povlView.setPlan(-1);")
    magenta = _hex(browser.execute_script("return window.povlView.colours.forecasts[0]"))

    def count() -> int:
        image = _screenshot(browser)
        return int((np.abs(image - magenta).max(axis=2) <= 40).sum())

    browser.execute_script("window.povlView.setForecasts(true)")
    shown = count()
    browser.execute_script("window.povlView.setForecasts(false)")
    hidden = count()
    assert shown > 200 and hidden < shown / 20


def test_a_planning_scenario_shows_the_ev_where_the_log_has_it(browser, page: Path) -> None:
    _open(browser, page)
    browser.execute_script("window.povlView.setPlan(1); window.povlView.setForecasts(false);")
    # a frame inside the scenario: scan for one where the plan has a step
    found = browser.execute_script("""
        for (let i = 0; i < window.povlView.frameCount; i++) { window.povlView.seek(i);
          if (window.povlView.planPosition()) return i; } return -1;""")
    assert found >= 0
    browser.execute_script(f"window.povlView.seek({found + 5})")
    ev = browser.execute_script("return window.povlView.planPosition()")
    browser.execute_script(f"window.povlView.setView({ev[0]}, {ev[1]}, 8)")
    image = _screenshot(browser)
    red = _hex(browser.execute_script("return window.povlView.colours.ev"))
    pixel = _pixel(image, browser.execute_script(f"return window.povlView.toPage({ev[0]}, {ev[1]})"))
    assert np.abs(pixel - red).max() <= 40, pixel
    assert "plan CV (replay world)" in browser.find_element("id", "info").text


def test_bad_view_inputs_fail_in_one_line(recording_file: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.parquet"
    bad.write_text("not parquet")
    done = run_povl("view", str(recording_file), "--forecasts", str(bad), "--out", str(tmp_path / "v.html"))
    assert done.returncode == 2 and "not a forecast file" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "v.html").exists()
    log = tmp_path / "bad.npz"
    np.savez(log, nothing=np.zeros(1))
    done = run_povl("view", str(recording_file), "--plan-log", str(log), "--out", str(tmp_path / "v.html"))
    assert done.returncode == 2 and "per-step log" in done.stderr
    done = run_povl("view", str(recording_file), "--start", "1000", "--out", str(tmp_path / "v.html"))
    assert done.returncode == 2 and "holds no frame" in done.stderr
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    other = tmp_path / "other.parquet"
    columns = {name: pa.array([0.0]) for name in ("x", "y", "cov_xx", "cov_xy", "cov_yy")}
    table = pa.table({"track_id": pa.array([1]), "frame": pa.array([0]), "step": pa.array([5]), **columns})
    pq.write_table(table.replace_schema_metadata({"povl": json.dumps({"recording_id": 999})}), other)
    done = run_povl("view", str(recording_file), "--forecasts", str(other), "--out", str(tmp_path / "v.html"))
    assert done.returncode == 2 and "forecasts of recording 999" in done.stderr
    assert not (tmp_path / "v.html").exists()


def test_serve_answers_on_the_loopback_only(recording_file: Path, tmp_path: Path) -> None:
    import subprocess
    import sys
    import urllib.request

    out = tmp_path / "v.html"
    process = subprocess.Popen([sys.executable, "-m", "povl", "view", str(recording_file), "--out", str(out),
                                "--serve", "--port", "0", "--end", "5"], stdout=subprocess.PIPE, text=True)
    try:
        url = ""
        deadline = time.monotonic() + 120
        while not url.startswith("serving"):
            assert time.monotonic() < deadline and process.poll() is None, "povl view --serve never served"
            url = process.stdout.readline().strip()
        address = url.split()[1]
        assert address.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(address, timeout=10) as response:
            assert b"povl-data" in response.read()
    finally:
        process.kill()
        process.wait()
