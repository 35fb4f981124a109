"""The wide benchmark: sites drawn from ranges, a mixed driver population, queues and tracking noise.

Also pins the default generator's output: the routes, networks, maps and site files of the five
fixed sites hash to what the generator wrote before the wide benchmark existed.
"""

from __future__ import annotations

import hashlib
import json
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from povl.atomic import config_hash
from povl.data import read_recording
from povl.data.tracking_noise import TrackingNoise, perturb_tracks
from povl.sim import ALL_SITES, SITES, InterchangeSite, TrafficSpec, generate_benchmark
from povl.sim.benchmark import _config, default_recordings, extended_recordings
from povl.sim.exid_writer import add_tracking_noise, write_map
from povl.sim.map_builder import build_site_map
from povl.sim.map_interchange import build_interchange_map
from povl.sim.network import read_network, write_network
from povl.sim.network_interchange import read_interchange_network, write_interchange_network
from povl.sim.random_sites import (
    MAX_LATERAL_ACCEL,
    SiteRanges,
    draw_site,
    draw_sites,
    slip_road_min_radius,
    view_window,
)
from povl.sim.traffic import STEP_LENGTH_S, DriverMix, vehicle_classes, write_interchange_routes, write_routes
from povl.sim.wide import WideTraffic, wide_recordings

# sha256 (first 16 hex digits) of what the generator wrote for the fixed sites before the wide
# benchmark was added: routes for two demands, site JSON, netconvert inputs, lanelet2 map, site file
BEFORE = {
    "straight-long": {
        "routes_1400": "2457de590c77c77f", "routes_700": "da2654343b3a04f1", "json": "3631e95bbb265f6d",
        "nod": "fe71ea02274efd75", "edg": "93a192e4d899ce35", "con": "4830c1ea96537ff9",
        "osm": "5b11aacaf6897e68", "yaml": "5e18b0a66fc7912a",
    },
    "curved-3lane": {
        "routes_1400": "b015f283da0ba80d", "routes_700": "e266ef0d176063d8", "json": "6f416ed175cbdfc7",
        "nod": "6554f596bbf13bc6", "edg": "1d82c41a8393dd71", "con": "48f6d023484eefcc",
        "osm": "1cc6125781323972", "yaml": "633a40acb743750f",
    },
    "short-merge": {
        "routes_1400": "2457de590c77c77f", "routes_700": "da2654343b3a04f1", "json": "c8ea1303c9723515",
        "nod": "4472681186da646f", "edg": "76ba79fdeeb2c2e3", "con": "4830c1ea96537ff9",
        "osm": "6066abe8d206cbee", "yaml": "c2c51cfb70cba690",
    },
    "weaving": {
        "routes_1400": "5a1486c2121a8e94", "routes_700": "531ffe2108ffad5e", "json": "fb517dc7723bd18d",
        "nod": "d81396e221e1be3e", "edg": "ba746288960e9f70", "con": "fa04701aab07ea6d",
        "osm": "115aec9644b3a530", "yaml": "a2d7dbff1ece86ec",
    },
    "exit": {
        "routes_1400": "e52dbb8fc98dc823", "routes_700": "4745b671b631d216", "json": "4382d43b9c970545",
        "nod": "cc2b9d78ebe09738", "edg": "7a7589eded55d49f", "con": "8ba905ae68e8a2cf",
        "osm": "8e57e4f4e6538f74", "yaml": "14c4dc6156763962",
    },
}
# the benchmarks' configurations, generator version 3 (recorded centres; version 2: "3c83e0c50db6671b",
# "cdd7c50473c8129a"): only a deliberate generator version bump may change them
CONFIG_BEFORE = {"default": "f2d053513cc6a3fd", "extended": "dff8181935ec63a3"}
DEMANDS = {"routes_1400": TrafficSpec(1400.0, 700.0), "routes_700": TrafficSpec(700.0, 300.0, 0.2, 0.05)}
MODEL_ATTRIBUTES = {  # what SUMO reads for each model, and what it must not be given
    "Krauss": ({"accel", "decel", "tau", "sigma"}, {"actionStepLength", "cc1", "treaction"}),
    "IDM": ({"accel", "decel", "tau", "delta", "actionStepLength"}, {"sigma", "cc1", "treaction"}),
    "EIDM": ({"accel", "decel", "tau", "treaction", "sigmaerror"}, {"sigma", "cc1", "actionStepLength"}),
    "W99": ({"cc1", "cc2", "cc8", "decel", "actionStepLength"}, {"tau", "accel", "sigma"}),
}


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def _fixed_site_outputs(name: str, work: Path) -> dict[str, str]:
    """The hashes of ``BEFORE`` for one fixed site, written now under ``work``."""
    site = ALL_SITES[name]
    out = {"json": _digest(json.dumps(site.to_json(), sort_keys=True).encode())}
    for key, traffic in DEMANDS.items():
        folder = work / key
        folder.mkdir()
        writer = write_interchange_routes if isinstance(site, InterchangeSite) else write_routes
        out[key] = _digest(writer(site, traffic, 360.0, folder).read_bytes())
    net_dir = work / "net"
    net_dir.mkdir()
    if isinstance(site, InterchangeSite):
        site_map = build_interchange_map(site, read_interchange_network(write_interchange_network(site, net_dir), site))
    else:
        site_map = build_site_map(site, read_network(write_network(site, net_dir), site.main_path()))
    for part in ("nod", "edg", "con"):
        out[part] = _digest((net_dir / f"site.{part}.xml").read_bytes())
    osm, yaml_file = write_map(site, site_map, work / "dataset")
    out["osm"], out["yaml"] = _digest(osm.read_bytes()), _digest(yaml_file.read_bytes())
    return out


@pytest.mark.parametrize("name", list(BEFORE))
def test_fixed_sites_write_what_they_wrote_before(name: str, tmp_path: Path) -> None:
    assert _fixed_site_outputs(name, tmp_path) == BEFORE[name]


def test_default_and_extended_benchmark_configurations_are_unchanged() -> None:
    assert config_hash(_config(default_recordings())) == CONFIG_BEFORE["default"]
    assert config_hash(_config(extended_recordings())) == CONFIG_BEFORE["extended"]
    assert "drivers" not in TrafficSpec(1000.0, 500.0).to_json()


# -- sites drawn from ranges ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def drawn() -> list:
    """300 drawn sites: 60 for each of five seeds."""
    return [site for seed in range(5) for site in draw_sites(60, seed)]


def _covers(values: np.ndarray, bounds: tuple[float, float], slack: float = 0.08) -> None:
    """All ``values`` inside ``bounds`` and both ends reached to within ``slack`` of the range."""
    lo, hi = bounds
    assert values.min() >= lo - 1e-9 and values.max() <= hi + 1e-9
    assert values.min() <= lo + slack * (hi - lo) and values.max() >= hi - slack * (hi - lo)


def test_drawn_sites_cover_the_ranges(drawn: list) -> None:
    r = SiteRanges()
    col = {name: np.array([getattr(s, name) for s in drawn], dtype=np.float64) for name in (
        "n_main_lanes", "lane_width", "main_radius", "acceleration_length", "ramp_length", "ramp_offset",
        "ramp_exponent", "ramp_parallel", "speed_limit", "ramp_speed", "heading")}
    assert set(col["n_main_lanes"]) == {2.0, 3.0, 4.0}
    for name in ("lane_width", "acceleration_length", "ramp_length", "ramp_offset", "ramp_exponent", "ramp_parallel"):
        _covers(col[name], getattr(r, name))
    radius = col["main_radius"]
    assert 0.15 <= np.isinf(radius).mean() <= 0.35
    _covers(radius[np.isfinite(radius) & (radius > 0)], r.radius, 0.1)  # curving left
    _covers(np.abs(radius[radius < 0]), r.radius, 0.1)  # curving right
    assert Counter(np.round(col["speed_limit"] * 3.6)).keys() == {80.0, 100.0, 120.0, 130.0}
    _covers(col["ramp_speed"] * 3.6, r.ramp_speed_kmh, 0.0)
    _covers(col["heading"], (-np.pi, np.pi), 0.05)
    assert 0.3 <= np.mean([s.bottleneck is not None for s in drawn]) <= 0.55


def test_drawn_sites_are_distinct_locations_with_consistent_geometry(drawn: list) -> None:
    sites = draw_sites(60, 0)
    assert [s.location_id for s in sites] == list(range(21, 81))
    assert all(s.name == f"wide-{s.location_id}" for s in sites)
    origins = {s.utm_origin for s in drawn} | {s.utm_origin for s in ALL_SITES.values()}
    assert len(origins) == len(drawn) + len(ALL_SITES)
    for s in drawn:
        assert s.view == view_window(s.ramp_length, s.acceleration_length)
        assert -s.upstream < -s.ramp_length < s.view[0] < 0.0 < s.acceleration_length < s.view[1] < s.main_end
        # SUMO's drivers do not slow for curves: the limits leave at most MAX_LATERAL_ACCEL
        assert s.speed_limit**2 / abs(s.main_radius) <= MAX_LATERAL_ACCEL + 1e-9
        assert s.ramp_speed**2 / slip_road_min_radius(s) <= MAX_LATERAL_ACCEL + 1e-9
        if s.bottleneck is not None:
            assert s.view[1] + 60.0 < s.bottleneck.start < s.main_end - 100.0
            assert s.bottleneck.lanes == s.n_main_lanes - 1 and s.bottleneck.speed < s.speed_limit


def test_view_window_is_the_rule_of_the_default_sites() -> None:
    for site in SITES.values():
        assert view_window(site.ramp_length, site.acceleration_length) == site.view


def test_draws_are_deterministic_per_seed() -> None:
    assert draw_sites(12, 7) == draw_sites(12, 7)
    assert draw_sites(5, 7) == draw_sites(12, 7)[:5] and draw_site(11, 7) == draw_sites(12, 7)[11]
    assert draw_sites(12, 8) != draw_sites(12, 7)
    assert [s.to_json() for s in wide_recordings(6, 3)] == [s.to_json() for s in wide_recordings(6, 3)]
    with pytest.raises(ValueError):
        draw_sites(61, 0)


def test_wide_recordings_split_train_and_val_only() -> None:
    specs = wide_recordings(24, 1)
    assert [s.recording_id for s in specs] == list(range(21, 45))
    splits = Counter(s.split for s in specs)
    assert splits == {"train": 19, "val": 5}
    flows = np.array([s.traffic.main_flow for s in specs])
    val = np.array([s.split == "val" for s in specs])
    assert flows[val].min() < np.median(flows) < flows[val].max(), "validation spans the demand"
    assert flows.min() < 800.0 and flows.max() > 1600.0, "demand from free flow to congestion"


def test_plain_traffic_keeps_sites_demand_and_splits() -> None:
    mixed = wide_recordings(8, 1)
    plain = wide_recordings(8, 1, traffic=WideTraffic(mixed_traffic=False))
    for m, p in zip(mixed, plain, strict=True):
        assert (p.site_def, p.split, p.seed) == (m.site_def, m.split, m.seed)
        assert (p.traffic.main_flow, p.traffic.ramp_flow, p.traffic.truck_share, p.traffic.speed_spread) == (
            m.traffic.main_flow, m.traffic.ramp_flow, m.traffic.truck_share, m.traffic.speed_spread)
        assert m.traffic.drivers is not None and m.tracking_noise is not None
        assert p.traffic.drivers is None and p.tracking_noise is None


# -- the driver population ------------------------------------------------------------------------


def test_route_file_holds_every_car_following_model(tmp_path: Path) -> None:
    site = next(s for s in draw_sites(10, 0) if s.bottleneck is not None)
    traffic = TrafficSpec(1200.0, 600.0, drivers=DriverMix(seed=5))
    root = ET.parse(write_routes(site, traffic, 60.0, tmp_path)).getroot()
    vtypes = root.findall("./vTypeDistribution/vType")
    assert len(vtypes) == 6 * DriverMix().profiles
    classes = vehicle_classes()
    assert all(v.get("id") in classes for v in vtypes)
    assert abs(sum(float(v.get("probability")) for v in vtypes) - 1.0) < 1e-4
    models = Counter(v.get("carFollowModel") for v in vtypes)
    assert set(models) == {"Krauss", "IDM", "EIDM", "W99"}
    assert min(models.values()) >= 6  # at least one per vehicle body and model
    for v in vtypes:
        needed, banned = MODEL_ATTRIBUTES[v.get("carFollowModel")]
        assert needed <= set(v.attrib) and not banned & set(v.attrib), v.attrib
        headway = float(v.get("cc1") or v.get("tau"))
        assert 0.6 <= headway <= 1.9
        if "actionStepLength" in v.attrib:
            steps = float(v.get("actionStepLength")) / STEP_LENGTH_S
            assert abs(steps - round(steps)) < 1e-6 and float(v.get("actionStepLength")) <= headway
    taus = [float(v.get("tau") or v.get("cc1")) for v in vtypes if v.get("vClass") == "passenger"]
    assert np.ptp(taus) > 0.6, "headways spread over the range"
    routes = {r.get("id"): r.get("edges").split() for r in root.findall("route")}
    assert routes["through"][-1] == "main_neck" and routes["merge"][-1] == "main_neck"


def test_tracking_noise_is_small_correlated_and_consistent() -> None:
    n_frames, n_tracks = 1500, 40
    frame = np.tile(np.arange(n_frames), n_tracks)
    track = np.repeat(np.arange(n_tracks), n_frames)
    x = 25.0 * frame * STEP_LENGTH_S
    clean = pd.DataFrame({
        "track_id": track, "frame": frame, "x": x, "y": np.zeros_like(x), "s": x, "d": np.zeros_like(x),
        "heading": np.zeros_like(x), "vx": np.full_like(x, 25.0), "vy": np.zeros_like(x),
        "ax": np.zeros_like(x), "ay": np.zeros_like(x),
    })
    from povl.road import ReferencePath

    main = ReferencePath(np.array([[-100.0, 0.0], [2000.0, 0.0]]))
    noisy = add_tracking_noise(clean, main, TrackingNoise(sigma_m=0.08, seed=3))
    ex = (noisy["x"] - clean["x"]).to_numpy().reshape(n_tracks, n_frames)
    ey = (noisy["y"] - clean["y"]).to_numpy().reshape(n_tracks, n_frames)
    assert 0.05 < np.std(ex) < 0.11 and 0.05 < np.std(ey) < 0.11 and np.abs(ex).max() < 0.4
    lag = 10  # 0.4 s: about 0.9 for the default band of 0.04-0.4 Hz, 0 for frame-wise white noise
    corr = np.mean(ex[:, lag:] * ex[:, :-lag]) / np.mean(ex * ex)
    assert corr > 0.75, "the error is correlated over several frames"
    assert abs(np.corrcoef(ex[0], ex[1])[0, 1]) < 0.5 and abs(np.corrcoef(ex[0], ey[0])[0, 1]) < 0.5
    np.testing.assert_allclose(noisy["d"], noisy["y"], atol=1e-9)  # the main frame follows the positions
    vx = noisy["vx"].to_numpy().reshape(n_tracks, n_frames)
    np.testing.assert_allclose(vx[:, 1:-1], (ex[:, 2:] - ex[:, :-2]) / (2 * STEP_LENGTH_S) + 25.0, atol=1e-9)
    assert np.std(vx - 25.0) < 0.2  # a tracker's velocity noise, not a jump per frame
    assert (noisy["heading"] == clean["heading"]).all()
    again = add_tracking_noise(clean, main, TrackingNoise(sigma_m=0.08, seed=3))
    assert again.equals(noisy)


def test_tracking_noise_does_not_differentiate_the_files_rounding() -> None:
    """highD stores centimetres: the perturbed kinematics are the recorded ones plus the error's
    own, never twice-differenced rounding (which alone is metres per second squared at 25 Hz)."""
    frame = np.arange(750)
    t = frame / 25.0
    x = np.round(30.0 * t + 0.2 * t**2, 2)  # cm, as a highD file holds them
    clean = pd.DataFrame({"track_id": 0, "frame": frame, "x": x, "y": np.round(0.05 * np.sin(t), 2),
                          "heading": 0.0, "vx": 30.0 + 0.4 * t, "vy": 0.05 * np.cos(t),
                          "ax": np.full_like(t, 0.4), "ay": -0.05 * np.sin(t)})
    unchanged = perturb_tracks(clean, TrackingNoise(sigma_m=0.0), 25.0)
    for column in ("vx", "vy", "ax", "ay"):
        np.testing.assert_allclose(unchanged[column], clean[column], atol=1e-12, err_msg=column)
    noisy = perturb_tracks(clean, TrackingNoise(sigma_m=0.08, seed=2), 25.0)
    assert np.std(noisy["ax"] - clean["ax"]) < 0.5 and np.std(noisy["vx"] - clean["vx"]) < 0.2


# -- a real SUMO run of two drawn sites -----------------------------------------------------------


@pytest.fixture(scope="module")
def wide_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """One free-flow and one congested (bottleneck) recording of two minutes at drawn sites, generated once."""
    specs = wide_recordings(8, 0, duration_s=120.0)
    free = next(s for s in specs if s.site_def.bottleneck is None and s.traffic.main_flow < 1000.0)
    jam = next(s for s in specs if s.site_def.bottleneck is not None and s.traffic.main_flow > 1500.0)
    out = tmp_path_factory.mktemp("wide")
    manifest, _ = generate_benchmark(out, [free, jam], workers=1, progress=False)
    return out, manifest


def test_wide_recordings_read_back_and_prepare(wide_dataset: tuple[Path, dict], tmp_path: Path) -> None:
    from povl.features import prepare

    out, manifest = wide_dataset
    by_id = {rec["recording_id"]: rec for rec in manifest["recordings"]}
    for rid, rec in by_id.items():
        recording = read_recording(out / "data" / f"{rid:02d}_tracks.csv")
        site = manifest["config"]["sites"][rec["site"]]
        assert recording.tracks["track_id"].nunique() == rec["tracks"] > 10
        assert recording.road.site["geometry"]["n_main_lanes"] == site["n_main_lanes"]
        assert (out / "maps" / "lanelet2" / f"{rid}_{rec['site']}.osm").is_file()
        t = recording.tracks
        assert np.abs(t["a_lon"]).max() < 10.0 and np.abs(t["a_lat"]).max() < 6.0
        assert (np.hypot(t["vx"], t["vy"]) < 50.0).all()
        assert rec["tracking_noise"]["sigma_m"] > 0.0
    prepared, _ = prepare(out, tmp_path / "prepared", workers=1, progress=False)
    counts = {split: prepared["totals"][split]["samples"] for split in ("train", "val", "test")}
    assert counts["test"] == 0 and counts["train"] + counts["val"] > 1000


def test_a_bottleneck_queues_main_lanes_inside_the_view(wide_dataset: tuple[Path, dict]) -> None:
    _, manifest = wide_dataset
    shares = {rec["site"]: rec["slow_main_share"] for rec in manifest["recordings"]}
    sites = manifest["config"]["sites"]
    jam = next(name for name in shares if sites[name]["bottleneck"] is not None)
    free = next(name for name in shares if sites[name]["bottleneck"] is None)
    assert shares[jam] > 0.05, "vehicles below 2 m/s on the main lanes in the recorded area"
    assert shares[free] < 0.01


def test_lateral_smoothing_holds_standing_vehicles_and_follows_bends() -> None:
    from povl.sim.trajectories import local_linear_distance_smooth
    from povl.trackops import distance_average, track_bounds

    # a vehicle drives 50 m, then stands until the end of the run while SUMO slides it 1 m sideways
    travelled = np.concatenate([np.linspace(0.0, 50.0, 200), np.full(100, 50.0)])
    lateral = np.concatenate([np.zeros(200), np.linspace(0.0, 1.0, 100)])
    first, last = track_bounds(np.zeros(300, dtype=np.int64))
    held = local_linear_distance_smooth(lateral, travelled, first, last, 10.0)
    assert np.ptp(held[200:]) < 1e-9 and abs(held[-1]) < 0.05, "no sideways motion without travel"
    assert np.ptp(distance_average(lateral, travelled, first, last, 10.0)[200:]) > 0.5  # the symmetric window slides
    # a slip road bending away (lateral offset linear in distance): one-sided windows stay unbiased
    rng = np.random.default_rng(1)
    codes = np.repeat([0, 1], [300, 200])
    first, last = track_bounds(codes)
    travelled = np.concatenate([np.cumsum(rng.uniform(0.0, 1.6, 300)), np.cumsum(rng.uniform(0.0, 0.4, 200))])
    bend = -0.4 * travelled
    np.testing.assert_allclose(local_linear_distance_smooth(bend, travelled, first, last, 10.0), bend, atol=1e-6)


def test_online_features_equal_prepare_at_drawn_sites(wide_dataset: tuple[Path, dict]) -> None:
    """The online scene places vehicles as prepare does at drawn on-ramp sites too (free flow and a jam)."""
    from povl.data import read_recording
    from povl.road import PATH_MAIN
    from tests.test_online import _assert_same

    out, manifest = wide_dataset
    for record in manifest["recordings"]:
        offline = _assert_same(read_recording(out / "data" / f"{record['recording_id']:02d}_tracks.csv"))
        assert (offline["path"] != PATH_MAIN).mean() > 0.01, "slip-road vehicles are covered"
