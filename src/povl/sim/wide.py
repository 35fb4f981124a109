"""The "wide" benchmark: one recording at each of ``N`` drawn on-ramp sites, with a less regular traffic.

Recording ``20 + i`` (``i = 1..N``) is simulated at drawn site ``wide-<20 + i>``
(:func:`povl.sim.random_sites.draw_sites`) with demand drawn from free flow to congestion
(:class:`WideTraffic`), a drawn driver population (:class:`povl.sim.traffic.DriverMix`: Krauss,
IDM, EIDM and W99 drivers with spread headways, accelerations, decelerations, gaps, speeds and
reaction times) and tracking-like position noise (:class:`povl.data.tracking_noise.TrackingNoise`).
At a site with a downstream bottleneck the demand is drawn from the congested end, so queues
reach back into the recorded area. About 80 % of the recordings train and 20 % validate (stratified
by demand); none tests: the default benchmark's test recordings stay the test set.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from povl.data.tracking_noise import TrackingNoise
from povl.sim.generate import RecordingSpec
from povl.sim.random_sites import SiteRanges, draw_sites
from povl.sim.sites import DrawnSite
from povl.sim.traffic import DriverMix, TrafficSpec

DEFAULT_WIDE_DURATION_S = 300.0


@dataclass(frozen=True)
class WideTraffic:
    """Ranges of a wide recording's traffic (uniform draws).

    Attributes:
        load: demand level in ``[0, 1]`` (free flow to congestion) at a site without bottleneck.
        congested_load: demand level at a site with a downstream bottleneck.
        main_flow: main-carriageway demand [veh/h/lane] at load 0 and 1.
        ramp_flow: slip-road demand [veh/h] at load 0 and 1 (scaled by a further U(0.7, 1.3)).
        truck_share: share of trucks.
        speed_spread: standard deviation of a driver's desired-speed factor around its profile's.
        noise_sigma: standard deviation [m] of the tracking-like position error.
        val_share: share of recordings in the validation split.
        mixed_traffic: the drawn driver population and the tracking noise; ``False`` keeps the same
            sites, demand and splits with SUMO's default Krauss population and exact positions (the
            traffic-mix ablation).
    """

    load: tuple[float, float] = (0.0, 1.0)
    congested_load: tuple[float, float] = (0.6, 1.0)
    main_flow: tuple[float, float] = (400.0, 1900.0)
    ramp_flow: tuple[float, float] = (150.0, 1000.0)
    truck_share: tuple[float, float] = (0.05, 0.25)
    speed_spread: tuple[float, float] = (0.06, 0.14)
    noise_sigma: tuple[float, float] = (0.03, 0.10)
    val_share: float = 0.2
    mixed_traffic: bool = True


def draw_traffic(site: DrawnSite, seed: int, ranges: WideTraffic | None = None) -> tuple[float, TrafficSpec]:
    """The demand level and traffic of the recording at ``site`` (a pure function of site id and seed)."""
    ranges = ranges or WideTraffic()
    rng = np.random.default_rng([seed, site.location_id, 1])
    load = float(rng.uniform(*(ranges.load if site.bottleneck is None else ranges.congested_load)))
    main_flow = ranges.main_flow[0] + load * (ranges.main_flow[1] - ranges.main_flow[0])
    ramp_flow = (ranges.ramp_flow[0] + load * (ranges.ramp_flow[1] - ranges.ramp_flow[0])) * rng.uniform(0.7, 1.3)
    truck_share = round(float(rng.uniform(*ranges.truck_share)), 3)
    speed_spread = round(float(rng.uniform(*ranges.speed_spread)), 3)
    drivers = DriverMix(seed=int(rng.integers(1 << 31)))  # drawn either way, so the plain variant's draws match
    traffic = TrafficSpec(
        main_flow=round(main_flow, -1), ramp_flow=round(float(ramp_flow), -1),
        truck_share=truck_share, speed_spread=speed_spread, drivers=drivers if ranges.mixed_traffic else None,
    )
    return load, traffic


def _validation(loads: np.ndarray, share: float) -> np.ndarray:
    """``(N,)`` whether each recording validates: ``round(share * N)`` of them, evenly spread over the loads."""
    n = len(loads)
    n_val = round(share * n)
    if n_val == 0:
        return np.zeros(n, dtype=bool)
    order = np.argsort(loads, kind="stable")
    picks = order[((np.arange(n_val) + 0.5) * n / n_val).astype(int)]
    out = np.zeros(n, dtype=bool)
    out[picks] = True
    return out


def wide_recordings(
    n: int, seed: int = 0, duration_s: float = DEFAULT_WIDE_DURATION_S,
    sites: SiteRanges | None = None, traffic: WideTraffic | None = None,
) -> list[RecordingSpec]:
    """The wide benchmark's ``n`` recordings (ids ``sites.first_location_id ..``), deterministic for ``seed``.

    ``sites`` and ``traffic`` default to :class:`SiteRanges` and :class:`WideTraffic`.
    """
    traffic = traffic or WideTraffic()
    drawn = draw_sites(n, seed, sites)
    draws = [draw_traffic(site, seed, traffic) for site in drawn]
    val = _validation(np.array([load for load, _ in draws]), traffic.val_share)
    specs = []
    for i, (site, (_, spec_traffic)) in enumerate(zip(drawn, draws, strict=True)):
        rng = np.random.default_rng([seed, site.location_id, 2])
        noise = TrackingNoise(sigma_m=round(float(rng.uniform(*traffic.noise_sigma)), 3),
                              seed=int(rng.integers(1 << 31)))
        specs.append(RecordingSpec(
            recording_id=site.location_id, site=site.name, traffic=spec_traffic, duration_s=duration_s,
            seed=100_000 + 1000 * seed + site.location_id, split="val" if val[i] else "train",
            site_def=site, tracking_noise=noise if traffic.mixed_traffic else None, resolve_stuck=True,
        ))
    return specs


def wide_summary(manifest: dict[str, Any]) -> list[dict[str, Any]]:
    """Per recording of a wide benchmark: its site's parameters, demand, tracks, rows and slow main-lane share."""
    sites = manifest["config"]["sites"]
    rows = []
    for rec in manifest["recordings"]:
        site = sites[rec["site"]]
        radius = site["main_radius"]
        neck = site.get("bottleneck")
        rows.append({
            "rec": rec["recording_id"], "site": rec["site"], "split": rec["split"],
            "lanes": site["n_main_lanes"], "width": site["lane_width"],
            "radius": "inf" if radius is None else f"{radius:.0f}",
            "acc": f"{site['acceleration_length']:.0f}", "ramp": f"{site['ramp_length']:.0f}",
            "offset": f"{site['ramp_offset']:.0f}", "exp": site["ramp_exponent"],
            "par": f"{site['ramp_parallel']:.0f}",
            "vmax": f"{site['speed_limit'] * 3.6:.0f}", "vramp": f"{site['ramp_speed'] * 3.6:.0f}",
            "neck": "-" if neck is None else f"{neck['lanes']}@{neck['speed'] * 3.6:.0f}",
            "q_main": f"{rec['traffic']['main_flow']:.0f}", "q_ramp": f"{rec['traffic']['ramp_flow']:.0f}",
            "tracks": rec["tracks"], "rows": rec["rows"], "merges": rec["merges"],
            "slow": f"{rec.get('slow_main_share', 0.0):.3f}",
            "sim_s": round(sum(rec["timing_s"].values()), 1),
        })
    return rows
