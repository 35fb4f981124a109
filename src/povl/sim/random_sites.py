"""On-ramp sites drawn from ranges, the way real merge locations vary.

:func:`draw_sites` draws ``n`` :class:`povl.sim.sites.DrawnSite` s from :class:`SiteRanges`; the
``i``-th site depends only on the seed and ``i`` (so a longer draw extends a shorter one). Every
drawn site is an ordinary entry site: the same network, lanelet2 map and site-file writers build
it. The ranges are the full ones asked of the generator; all of them build (netconvert network,
lanelet2 map that routes, SUMO run), four lanes on a 450 m radius in either direction included,
so none is narrowed. Values are rounded (lengths to 1 m, widths to 0.05 m, radii to 10 m) so site
files stay readable.

Two couplings keep the drawn combinations physical, as road design does (SUMO's drivers do not
slow down for curves, so the speed limit has to): at the speed limit the lateral acceleration
stays below ``MAX_LATERAL_ACCEL`` on the main carriageway (only 130 km/h is excluded, on radii
below 521 m) and on the slip road. A slip road's tightest radius (over 10 m of its centre line,
the length over which lateral motion is smoothed) comes from its length, offset, exponent and
parallel part: where the drawn ramp speed is too fast for it, the limit is lowered (in 10 km/h
steps, not below the range's minimum); a shape too tight even for the minimum is drawn again.
Every range is still covered; only the tightest corner (short, strongly offset, high-exponent
slip roads at high ramp speeds) is thinned out.

Derived, as at the default sites:

- view window ``(-0.73 * ramp_length, acceleration_length + 125)`` rounded to 10 m (this gives
  exactly the default sites' windows from their lengths);
- ``upstream`` 600 m (the slip road starts at most 360 m before ``s = 0``), ``downstream`` 320 m,
  or, with a bottleneck, as far as its end;
- a downstream :class:`povl.sim.sites.Bottleneck` with probability ``bottleneck_share``: a work
  zone where the rightmost lane ends and the speed limit drops, ``bottleneck_gap`` metres beyond
  the recorded area (outside the map), ``bottleneck_length`` long.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from povl.sim.sites import Bottleneck, DrawnSite, Site

KMH = 1.0 / 3.6
MAX_DRAWN_SITES = 60
MAX_LATERAL_ACCEL = 2.5  # m/s^2 at the speed limit, on the main carriageway and the slip road
CURVATURE_WINDOW_M = 10.0  # arc length over which a slip road's curvature is measured
MAX_SHAPE_DRAWS = 200


@dataclass(frozen=True)
class SiteRanges:
    """Ranges of the drawn sites' parameters (``(low, high)`` drawn uniformly unless stated).

    Attributes:
        main_lanes: main-carriageway lanes, inclusive integer range.
        lane_width: lane width [m].
        straight_share: probability of a straight main carriageway.
        radius: magnitude [m] of a curved carriageway's radius; its sign (direction) is drawn
            with equal odds (negative curves right).
        acceleration_length: acceleration-lane length [m].
        ramp_length: slip-road length [m] (its extent along the main road).
        ramp_offset: lateral distance [m] of the slip road's start from the acceleration lane.
        ramp_exponent: slip-road shape exponent.
        ramp_parallel: length [m] over which the slip road runs parallel before it joins.
        speed_limits_kmh: main speed limits [km/h], drawn with equal odds.
        ramp_speed_kmh: slip-road speed limit [km/h] (rounded to 10 km/h).
        bottleneck_share: probability of a downstream bottleneck.
        bottleneck_speed_kmh: bottleneck speed limit [km/h] (rounded to 10 km/h; at most the
            site's limit less 20 km/h).
        bottleneck_gap: distance [m] from the view's end to the bottleneck.
        bottleneck_length: length [m] of the bottleneck section.
        upstream: main carriageway simulated before ``s = 0`` [m].
        downstream: main carriageway simulated after the acceleration lane without a bottleneck [m].
        utm_x: range [m] of ``xUtmOrigin`` (zone 32N).
        utm_y: range [m] of ``yUtmOrigin``.
        location_offset: half-width [m] of the range of each ``latLocation``/``lonLocation`` offset.
        first_location_id: ``locationId`` of the first site (``name`` ``wide-<locationId>``).
    """

    main_lanes: tuple[int, int] = (2, 4)
    lane_width: tuple[float, float] = (3.25, 3.75)
    straight_share: float = 0.25
    radius: tuple[float, float] = (450.0, 3000.0)
    acceleration_length: tuple[float, float] = (80.0, 300.0)
    ramp_length: tuple[float, float] = (180.0, 360.0)
    ramp_offset: tuple[float, float] = (15.0, 60.0)
    ramp_exponent: tuple[float, float] = (1.6, 3.0)
    ramp_parallel: tuple[float, float] = (15.0, 40.0)
    speed_limits_kmh: tuple[float, ...] = (80.0, 100.0, 120.0, 130.0)
    ramp_speed_kmh: tuple[float, float] = (50.0, 80.0)
    bottleneck_share: float = 0.4
    bottleneck_speed_kmh: tuple[float, float] = (40.0, 80.0)
    bottleneck_gap: float = 140.0
    bottleneck_length: float = 250.0
    upstream: float = 600.0
    downstream: float = 320.0
    utm_x: tuple[float, float] = (280_000.0, 320_000.0)
    utm_y: tuple[float, float] = (5_600_000.0, 5_660_000.0)
    location_offset: float = 250.0
    first_location_id: int = 21


def view_window(ramp_length: float, acceleration_length: float) -> tuple[float, float]:
    """The recorded ``(s_min, s_max)`` [m] of an entry site, from its slip-road and acceleration-lane lengths."""
    return float(round(-0.73 * ramp_length, -1)), float(round(acceleration_length + 125.0, -1))


def _uniform(rng: np.random.Generator, bounds: tuple[float, float], step: float) -> float:
    """A uniform draw from ``bounds`` rounded to a multiple of ``step``, kept inside ``bounds``."""
    value = round(rng.uniform(*bounds) / step) * step
    return float(np.clip(round(value, 6), *bounds))


def _draw_bottleneck(
    rng: np.random.Generator, ranges: SiteRanges, n_lanes: int, view_end: float, speed_limit: float
) -> Bottleneck | None:
    """A downstream bottleneck with probability ``ranges.bottleneck_share``, else ``None``.

    Its speed limit lies at least 20 km/h below the site's ``speed_limit`` [m/s].
    """
    if rng.uniform() >= ranges.bottleneck_share:
        return None
    low, high = ranges.bottleneck_speed_kmh
    speed = _uniform(rng, (low, max(low, min(high, speed_limit / KMH - 20.0))), 10.0) * KMH
    return Bottleneck(start=view_end + ranges.bottleneck_gap, lanes=n_lanes - 1, speed=speed)


def slip_road_min_radius(site: Site) -> float:
    """The tightest radius [m] of ``site``'s slip road: its heading change over ``CURVATURE_WINDOW_M`` of arc."""
    s, d = site.ramp_centre_frenet()
    x, y = site.main_path().to_cartesian(s, d)
    dx, dy = np.diff(x), np.diff(y)
    heading = np.unwrap(np.arctan2(dy, dx))
    mid_arc = np.cumsum(np.hypot(dx, dy)) - 0.5 * np.hypot(dx, dy)
    k = max(1, round(CURVATURE_WINDOW_M / float(np.median(np.hypot(dx, dy)))))
    if len(heading) <= k:
        return float("inf")
    curvature = np.abs(heading[k:] - heading[:-k]) / (mid_arc[k:] - mid_arc[:-k])
    peak = float(curvature.max())
    return float("inf") if peak <= 0.0 else 1.0 / peak


def _allowed_speed(radius: float, step_kmh: float = 10.0) -> float:
    """The highest speed [km/h], a multiple of ``step_kmh``, with at most ``MAX_LATERAL_ACCEL`` on ``radius`` [m]."""
    return float(np.floor(np.sqrt(MAX_LATERAL_ACCEL * abs(radius)) * 3.6 / step_kmh) * step_kmh)


def _draw_slip_road(
    rng: np.random.Generator, ranges: SiteRanges, site: DrawnSite
) -> tuple[float, float, float, float, float]:
    """``(length, offset, exponent, parallel, speed [m/s])`` of a slip road whose speed suits its curvature."""
    lowest = ranges.ramp_speed_kmh[0]
    for _ in range(MAX_SHAPE_DRAWS):
        length = _uniform(rng, ranges.ramp_length, 1.0)
        offset = _uniform(rng, ranges.ramp_offset, 1.0)
        exponent = _uniform(rng, ranges.ramp_exponent, 0.05)
        parallel = _uniform(rng, ranges.ramp_parallel, 1.0)
        speed_kmh = _uniform(rng, ranges.ramp_speed_kmh, 10.0)
        shaped = replace(site, ramp_length=length, ramp_offset=offset, ramp_exponent=exponent, ramp_parallel=parallel)
        allowed = _allowed_speed(slip_road_min_radius(shaped))
        if allowed >= lowest:
            return length, offset, exponent, parallel, min(speed_kmh, allowed) * KMH
    raise RuntimeError(f"no slip road of {ranges} is gentle enough for {lowest:g} km/h")


def draw_site(index: int, seed: int, ranges: SiteRanges | None = None) -> DrawnSite:
    """The ``index``-th drawn site of ``seed`` (a pure function of both; ``ranges`` default :class:`SiteRanges`)."""
    ranges = ranges or SiteRanges()
    rng = np.random.default_rng([seed, index])
    location_id = ranges.first_location_id + index
    n_lanes = int(rng.integers(ranges.main_lanes[0], ranges.main_lanes[1] + 1))
    lane_width = _uniform(rng, ranges.lane_width, 0.05)
    curved = rng.uniform() >= ranges.straight_share
    radius = _uniform(rng, ranges.radius, 10.0) * (1.0 if rng.uniform() < 0.5 else -1.0)
    main_radius = radius if curved else float("inf")
    acceleration_length = _uniform(rng, ranges.acceleration_length, 1.0)
    speeds = [v for v in ranges.speed_limits_kmh if v <= _allowed_speed(main_radius, 1.0)] or [
        min(ranges.speed_limits_kmh)]
    speed_limit = float(rng.choice(speeds)) * KMH
    heading = round(float(rng.uniform(-np.pi, np.pi)), 4)
    utm = (round(float(rng.uniform(*ranges.utm_x)), 2), round(float(rng.uniform(*ranges.utm_y)), 2))
    offset = rng.uniform(-ranges.location_offset, ranges.location_offset, 2).round(1)
    site = DrawnSite(
        location_id=location_id, name=f"wide-{location_id}", n_main_lanes=n_lanes, lane_width=lane_width,
        main_radius=main_radius, acceleration_length=acceleration_length,
        ramp_length=ranges.ramp_length[1], ramp_offset=ranges.ramp_offset[0], ramp_exponent=2.0,
        ramp_parallel=ranges.ramp_parallel[0], upstream=ranges.upstream, downstream=ranges.downstream,
        view=(0.0, 0.0), speed_limit=speed_limit, ramp_speed=ranges.ramp_speed_kmh[0] * KMH, utm_origin=utm,
        location_offset=(float(offset[0]), float(offset[1])), heading=heading,
    )
    ramp_length, ramp_offset, ramp_exponent, ramp_parallel, ramp_speed = _draw_slip_road(rng, ranges, site)
    view = view_window(ramp_length, acceleration_length)
    bottleneck = _draw_bottleneck(rng, ranges, n_lanes, view[1], speed_limit)
    downstream = ranges.downstream
    if bottleneck is not None:
        downstream = bottleneck.start + ranges.bottleneck_length - acceleration_length
    return replace(
        site, ramp_length=ramp_length, ramp_offset=ramp_offset, ramp_exponent=ramp_exponent,
        ramp_parallel=ramp_parallel, ramp_speed=ramp_speed, view=view, downstream=downstream, bottleneck=bottleneck,
    )


def draw_sites(n: int, seed: int, ranges: SiteRanges | None = None) -> list[DrawnSite]:
    """``n`` (at most ``MAX_DRAWN_SITES``) sites drawn from ``ranges``, deterministic for ``seed``.

    Location ids run from ``ranges.first_location_id``; site ``i`` is :func:`draw_site` ``(i, seed)``.
    """
    if not 0 <= n <= MAX_DRAWN_SITES:
        raise ValueError(f"between 0 and {MAX_DRAWN_SITES} sites can be drawn, not {n}")
    return [draw_site(i, seed, ranges) for i in range(n)]
