"""Generating one exiD-format recording of a site (entry, weaving section or exit) with SUMO."""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from povl.sim.exid_writer import write_map, write_recording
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
        site: name of a site in :data:`povl.sim.sites.ALL_SITES`.
        traffic: demand and driver mix.
        duration_s: recorded duration [s] (after a warm-up that is not recorded).
        seed: SUMO's random seed.
        split: ``train``, ``val`` or ``test``.
    """

    recording_id: int
    site: str
    traffic: TrafficSpec
    duration_s: float
    seed: int
    split: str = "train"

    def to_json(self) -> dict[str, object]:
        """Plain-JSON form."""
        return {
            "recording_id": self.recording_id, "site": self.site, "traffic": self.traffic.to_json(),
            "duration_s": self.duration_s, "seed": self.seed, "split": self.split,
        }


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


def _prepare(site: AnySite, traffic: TrafficSpec, duration_s: float, work: Path) -> tuple[SiteNetwork, Path]:
    """The site's SUMO network (read back into the main frame) and its route file, written in ``work``."""
    if isinstance(site, InterchangeSite):
        network = read_interchange_network(write_interchange_network(site, work), site)
        return network, write_interchange_routes(site, traffic, duration_s, work)
    network = read_network(write_network(site, work), site.main_path())
    return network, write_routes(site, traffic, duration_s, work)


def _site_map(site: AnySite, network: SiteNetwork) -> SiteMap:
    """The site's lanelet2 map, built from its network's lane shapes."""
    if isinstance(site, InterchangeSite):
        return build_interchange_map(site, network)
    return build_site_map(site, network)


def simulate_recording(spec: RecordingSpec, dataset_dir: Path) -> dict[str, object]:
    """Simulate ``spec`` and write it (CSVs, map, site file) under ``dataset_dir``; return a summary.

    The summary holds the spec, ``location_id``, ``tracks``, ``rows``, ``merges``, ``exits`` (sites
    with an off-ramp only), ``driving_hours``, the written ``files`` and per-stage ``timing_s``.
    """
    site = ALL_SITES[spec.site]
    clock = time.perf_counter()
    timing: dict[str, float] = {}

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timing[stage] = round(now - clock, 3)
        clock = now

    with tempfile.TemporaryDirectory(prefix="povl_sumo_") as tmp:
        work = Path(tmp)
        network, routes = _prepare(site, spec.traffic, spec.duration_s, work)
        lap("netconvert")
        fcd_file = run_simulation(network.net_file, routes, spec.duration_s, spec.seed, site.lane_width, work)
        lap("sumo")
        fcd = read_fcd(fcd_file)
    duration_frames = round(spec.duration_s * FRAME_RATE)
    tracks = build_tracks(fcd, network, site, duration_frames)
    lap("trajectories")
    site_map = _site_map(site, network)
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
        "driving_hours": len(tracks) / FRAME_RATE / 3600.0,
        "files": [str(p.relative_to(dataset_dir)) for p in [*files, map_path, site_file]],
        "timing_s": timing,
    }
