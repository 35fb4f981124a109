"""Generating one exiD-format recording of a site (entry, weaving section or exit) with SUMO."""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from povl.data.tracking_noise import TrackingNoise
from povl.sim.exid_writer import add_tracking_noise, write_map, write_recording
from povl.sim.fcd import read_fcd, run_simulation
from povl.sim.lanelet_location import locate_lanelets
from povl.sim.map_builder import build_site_map
from povl.sim.map_interchange import build_interchange_map
from povl.sim.network import SiteNetwork, read_network, write_network
from povl.sim.network_interchange import read_interchange_network, write_interchange_network
from povl.sim.site_map import ROLE_EXIT, ROLE_MAIN, ROLE_SLIP, SiteMap
from povl.sim.sites import ALL_SITES, AnySite, InterchangeSite
from povl.sim.traffic import FRAME_RATE, TrafficSpec, write_interchange_routes, write_routes
from povl.sim.trajectories import build_tracks


@dataclass(frozen=True)
class RecordingSpec:
    """What to simulate for one recording.

    Attributes:
        recording_id: levelX ``recordingId`` (also the file prefix ``NN_``).
        site: name of a site in :data:`povl.sim.sites.ALL_SITES`, or of ``site_def``.
        traffic: demand and driver mix.
        duration_s: recorded duration [s] (after a warm-up that is not recorded).
        seed: SUMO's random seed.
        split: ``train``, ``val`` or ``test``.
        site_def: the site itself where it is not one of ``ALL_SITES`` (a drawn site).
        tracking_noise: the position error the exiD writer adds (``None``: exact positions).
        resolve_stuck: handle vehicles stuck where a lane ends, as congested traffic needs: SUMO
            removes a vehicle that has waited ``STUCK_REMOVAL_S`` on a lane that ends (the end of
            the acceleration lane, a lane drop) instead of letting it block its neighbours for the
            rest of the run, and lateral offsets are smoothed by a local linear fit over windows
            cut at the track ends (:func:`povl.sim.trajectories.local_linear_distance_smooth`), so
            that standing vehicles do not slide sideways. Off for the default and extended benchmarks.
    """

    recording_id: int
    site: str
    traffic: TrafficSpec
    duration_s: float
    seed: int
    split: str = "train"
    site_def: AnySite | None = None
    tracking_noise: TrackingNoise | None = None
    resolve_stuck: bool = False

    def __post_init__(self) -> None:
        if self.site_def is not None and self.site_def.name != self.site:
            raise ValueError(f"site {self.site!r} differs from its definition's name {self.site_def.name!r}")

    def resolve_site(self) -> AnySite:
        """The site to simulate: ``site_def``, else the named one of ``ALL_SITES``."""
        return self.site_def if self.site_def is not None else ALL_SITES[self.site]

    def to_json(self) -> dict[str, object]:
        """Plain-JSON form (the options after ``split`` only where set; a drawn site's geometry is the benchmark's)."""
        out: dict[str, object] = {
            "recording_id": self.recording_id, "site": self.site, "traffic": self.traffic.to_json(),
            "duration_s": self.duration_s, "seed": self.seed, "split": self.split,
        }
        if self.tracking_noise is not None:
            out["tracking_noise"] = self.tracking_noise.to_json()
        if self.resolve_stuck:
            out["resolve_stuck"] = True
        return out


def _end_roles(tracks: pd.DataFrame, lanelet_ids: np.ndarray, site_map: SiteMap) -> tuple[np.ndarray, np.ndarray]:
    """Per track (in row order), the role of the lanelet of its first and of its last row."""
    role = {fp.lanelet_id: fp.role for fp in site_map.footprints}
    codes = tracks["track_id"].to_numpy()
    starts = np.flatnonzero(np.concatenate([[True], codes[1:] != codes[:-1]]))
    ends = np.concatenate([starts[1:], [len(codes)]]) - 1
    start_role = np.array([role.get(int(i), "") for i in lanelet_ids[starts]])
    end_role = np.array([role.get(int(i), "") for i in lanelet_ids[ends]])
    return start_role, end_role


def count_merges(tracks: pd.DataFrame, lanelet_ids: np.ndarray, site_map: SiteMap) -> int:
    """Tracks that start on the slip road and end on a main-carriageway lane."""
    start_role, end_role = _end_roles(tracks, lanelet_ids, site_map)
    return int(np.sum((start_role == ROLE_SLIP) & (end_role == ROLE_MAIN)))


def count_exits(tracks: pd.DataFrame, lanelet_ids: np.ndarray, site_map: SiteMap) -> int:
    """Tracks that end on the off-ramp (from the main carriageway or, at a weaving site, the slip road)."""
    _, end_role = _end_roles(tracks, lanelet_ids, site_map)
    return int(np.sum(end_role == ROLE_EXIT))


SLOW_SPEED_MS = 2.0  # rows slower than this [m/s] count as queued
STUCK_REMOVAL_S = 60.0  # with resolve_stuck: wait on an ending lane after which SUMO removes a vehicle


def slow_main_share(tracks: pd.DataFrame, lanelet_ids: np.ndarray, site_map: SiteMap) -> float:
    """Share of the rows on main-carriageway lanelets whose speed is below ``SLOW_SPEED_MS`` (0 without such rows)."""
    main = np.array([fp.lanelet_id for fp in site_map.footprints if fp.role == ROLE_MAIN])
    on_main = np.isin(lanelet_ids, main)
    if not on_main.any():
        return 0.0
    speed = np.hypot(tracks["vx"].to_numpy(), tracks["vy"].to_numpy())
    return float(np.mean(speed[on_main] < SLOW_SPEED_MS))


def site_files(site: AnySite, traffic: TrafficSpec, duration_s: float, work: Path) -> tuple[SiteNetwork, Path]:
    """The site's SUMO network (read back into the main frame) and its route file, written in ``work``."""
    if isinstance(site, InterchangeSite):
        network = read_interchange_network(write_interchange_network(site, work), site)
        return network, write_interchange_routes(site, traffic, duration_s, work)
    network = read_network(write_network(site, work), site.main_path())
    return network, write_routes(site, traffic, duration_s, work)


def site_map_of(site: AnySite, network: SiteNetwork) -> SiteMap:
    """The site's lanelet2 map, built from its network's lane shapes."""
    if isinstance(site, InterchangeSite):
        return build_interchange_map(site, network)
    return build_site_map(site, network)


def simulate_recording(spec: RecordingSpec, dataset_dir: Path) -> dict[str, object]:
    """Simulate ``spec`` and write it (CSVs, map, site file) under ``dataset_dir``; return a summary.

    The summary holds the spec, ``location_id``, ``tracks``, ``rows``, ``merges``, ``exits`` (sites
    with an off-ramp only), ``driving_hours``, the written ``files`` and per-stage ``timing_s``; a
    recording of a drawn site (``spec.site_def``) also holds ``slow_main_share`` (see
    :func:`slow_main_share`).
    """
    site = spec.resolve_site()
    clock = time.perf_counter()
    timing: dict[str, float] = {}

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timing[stage] = round(now - clock, 3)
        clock = now

    with tempfile.TemporaryDirectory(prefix="povl_sumo_") as tmp:
        work = Path(tmp)
        network, routes = site_files(site, spec.traffic, spec.duration_s, work)
        lap("netconvert")
        fcd_file = run_simulation(
            network.net_file, routes, spec.duration_s, spec.seed, site.lane_width, work,
            ballistic=spec.traffic.drivers is not None, remove_stuck_s=STUCK_REMOVAL_S if spec.resolve_stuck else None,
        )
        lap("sumo")
        fcd = read_fcd(fcd_file)
    duration_frames = round(spec.duration_s * FRAME_RATE)
    tracks = build_tracks(fcd, network, site, duration_frames, spec.resolve_stuck)
    if spec.tracking_noise is not None:
        tracks = add_tracking_noise(tracks, site.main_path(), spec.tracking_noise)
    lap("trajectories")
    site_map = site_map_of(site, network)
    lanelets = locate_lanelets(
        tracks["x"].to_numpy(), tracks["y"].to_numpy(), tracks["s"].to_numpy(), tracks["d"].to_numpy(),
        tracks["width"].to_numpy(), site_map,
    )
    lap("lanelets")
    map_path, site_file = write_map(site, site_map, dataset_dir)
    files = write_recording(tracks, lanelets, site, spec.recording_id, duration_frames, dataset_dir)
    lap("write")
    n_tracks = int(tracks["track_id"].nunique())
    return {
        **spec.to_json(),
        "location_id": site.location_id,
        "tracks": n_tracks,
        "rows": len(tracks),
        "merges": count_merges(tracks, lanelets.lanelet_id, site_map),
        **({"exits": count_exits(tracks, lanelets.lanelet_id, site_map)} if site_map.exit_lanelets else {}),
        **({"slow_main_share": round(slow_main_share(tracks, lanelets.lanelet_id, site_map), 4)}
           if spec.site_def is not None else {}),
        "driving_hours": len(tracks) / FRAME_RATE / 3600.0,
        "files": [str(p.relative_to(dataset_dir)) for p in [*files, map_path, site_file]],
        "timing_s": timing,
    }
