"""Sites of the SUMO generator: geometry, speeds and where the virtual drone looks.

A site is a main carriageway (``n_main_lanes`` lanes to the right of a reference line that is the
carriageway's left edge) with one ramp layout beside its rightmost lane:

- :class:`Site` (``entry``): a single-lane slip road that joins through an acceleration (merge)
  lane which ends; the sites of the default benchmark.
- :class:`InterchangeSite` ``weaving``: a slip road feeding an auxiliary lane that continues into
  an off-ramp; ``exit``: a deceleration lane, starting with a taper, that continues into an
  off-ramp.

All geometry is given in the Frenet frame of the main carriageway's left edge: ``s`` [m] along the
road with ``s = 0`` where the slip road meets the main carriageway (or the deceleration lane
reaches its full width), ``d`` [m] positive to the left. The slip road's centre line is
``d = d_lane - G * u**p`` with ``u = (s_parallel - s) / (L_ramp - s_parallel)`` on its approach,
so it leaves the main road at an angle and runs parallel to the auxiliary lane for its last
``ramp_parallel`` metres; an off-ramp mirrors that shape downstream of the auxiliary lane's end.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from povl.road import ReferencePath

SAMPLE_SPACING_M = 2.0
RampLayout = Literal["entry", "weaving", "exit"]


def _arc_path(s: np.ndarray, heading: float, radius: float, s_origin: float) -> ReferencePath:
    """A circular arc (or straight line for infinite ``radius``) through the origin, sampled at ``s`` [m]."""
    curvature = 0.0 if np.isinf(radius) else 1.0 / radius
    theta = heading + curvature * s
    if curvature == 0.0:
        x, y = s * np.cos(heading), s * np.sin(heading)
    else:
        x = (np.sin(theta) - np.sin(heading)) / curvature
        y = (np.cos(heading) - np.cos(theta)) / curvature
    return ReferencePath(np.stack([x, y], axis=1), s_origin=s_origin)


def _diverging_centre(
    s_join: float, length: float, offset: float, exponent: float, parallel: float, d_lane: float, upstream: bool
) -> tuple[np.ndarray, np.ndarray]:
    """``(s, d)`` [m] of a ramp centre line that runs ``parallel`` metres at ``d_lane`` next to ``s_join``
    and bends away by ``offset`` metres over the rest of ``length`` (before ``s_join`` if ``upstream``)."""
    n = int(np.ceil(length / SAMPLE_SPACING_M)) + 1
    if upstream:
        s = np.linspace(s_join - length, s_join, n)
        u = np.clip((s_join - parallel - s) / (length - parallel), 0.0, 1.0)
    else:
        s = np.linspace(s_join, s_join + length, n)
        u = np.clip((s - s_join - parallel) / (length - parallel), 0.0, 1.0)
    return s, d_lane - offset * u**exponent


class _SiteBase(ABC):
    """What every site derives from its fields: the main carriageway, its lanes and the slip road.

    A subclass is a dataclass with (at least) the fields annotated here and gives
    :attr:`main_end`.
    """

    n_main_lanes: int
    lane_width: float
    main_radius: float
    ramp_length: float
    ramp_offset: float
    ramp_exponent: float
    ramp_parallel: float
    upstream: float
    heading: float

    @property
    @abstractmethod
    def main_end(self) -> float:
        """``s`` [m] where the simulated main carriageway ends."""

    @property
    def aux_lane_d(self) -> float:
        """``d`` [m] of the centre line of the lane beside the rightmost main lane (acceleration or auxiliary lane)."""
        return -(self.n_main_lanes + 0.5) * self.lane_width

    def main_path(self) -> ReferencePath:
        """Left edge of the main carriageway, sampled every ``SAMPLE_SPACING_M``; ``s = 0`` as in the module doc."""
        s_end = self.main_end
        n = int(np.ceil((self.upstream + s_end) / SAMPLE_SPACING_M)) + 1
        return _arc_path(np.linspace(-self.upstream, s_end, n), self.heading, self.main_radius, self.upstream)

    def ramp_centre_frenet(self) -> tuple[np.ndarray, np.ndarray]:
        """Slip road centre line as ``(s, d)`` [m] in the main frame, from its start to ``s = 0``."""
        return _diverging_centre(
            0.0, self.ramp_length, self.ramp_offset, self.ramp_exponent, self.ramp_parallel, self.aux_lane_d, True
        )

    def to_json(self) -> dict[str, object]:
        """Plain-JSON description (infinite radius written as ``null``)."""
        out = asdict(self)
        out["main_radius"] = None if np.isinf(self.main_radius) else self.main_radius
        return out


@dataclass(frozen=True)
class Site(_SiteBase):
    """One merge location.

    Attributes:
        location_id: levelX ``locationId``.
        name: short name, used in file names.
        n_main_lanes: lanes of the main carriageway (without the acceleration lane).
        lane_width: lane width [m].
        main_radius: radius [m] of the main carriageway (``inf`` for straight; negative curves right).
        acceleration_length: length [m] of the acceleration lane from ``s = 0``.
        ramp_length: longitudinal extent [m] of the slip road before ``s = 0``.
        ramp_offset: lateral distance [m] between slip road and acceleration lane at its start.
        ramp_exponent: shape exponent ``p`` of the slip road (higher bends more near its start).
        ramp_parallel: length [m] over which the slip road runs parallel before ``s = 0``.
        upstream: main carriageway simulated before ``s = 0`` [m].
        downstream: main carriageway simulated after the acceleration lane [m].
        view: ``(s_min, s_max)`` [m] of the recorded area.
        speed_limit: main carriageway speed limit [m/s].
        ramp_speed: slip road speed limit [m/s].
        utm_origin: ``(xUtmOrigin, yUtmOrigin)`` [m], UTM zone 32N.
        location_offset: offset [m] of ``latLocation``/``lonLocation`` from the UTM origin.
        heading: direction [rad] of the main carriageway at ``s = 0`` in local coordinates.
    """

    location_id: int
    name: str
    n_main_lanes: int
    lane_width: float
    main_radius: float
    acceleration_length: float
    ramp_length: float
    ramp_offset: float
    ramp_exponent: float
    ramp_parallel: float
    upstream: float
    downstream: float
    view: tuple[float, float]
    speed_limit: float
    ramp_speed: float
    utm_origin: tuple[float, float]
    location_offset: tuple[float, float]
    heading: float

    @property
    def kind(self) -> RampLayout:
        """The ramp layout: ``entry`` (an on-ramp whose acceleration lane ends)."""
        return "entry"

    @property
    def main_end(self) -> float:
        """``s`` [m] where the simulated main carriageway ends."""
        return self.acceleration_length + self.downstream


SITES: dict[str, Site] = {
    site.name: site
    for site in (
        Site(
            location_id=1, name="straight-long", n_main_lanes=2, lane_width=3.75,
            main_radius=float("inf"), acceleration_length=260.0, ramp_length=320.0,
            ramp_offset=28.0, ramp_exponent=2.0, ramp_parallel=30.0, upstream=650.0,
            downstream=320.0, view=(-230.0, 380.0), speed_limit=120 / 3.6, ramp_speed=80 / 3.6,
            utm_origin=(297_614.18, 5_628_742.55), location_offset=(180.0, -95.0), heading=0.35,
        ),
        Site(
            location_id=2, name="curved-3lane", n_main_lanes=3, lane_width=3.6,
            main_radius=650.0, acceleration_length=190.0, ramp_length=300.0,
            ramp_offset=55.0, ramp_exponent=2.6, ramp_parallel=25.0, upstream=600.0,
            downstream=300.0, view=(-220.0, 320.0), speed_limit=100 / 3.6, ramp_speed=70 / 3.6,
            utm_origin=(302_118.72, 5_633_918.06), location_offset=(-140.0, 210.0), heading=-1.1,
        ),
        Site(
            location_id=3, name="short-merge", n_main_lanes=2, lane_width=3.5,
            main_radius=-1400.0, acceleration_length=110.0, ramp_length=240.0,
            ramp_offset=22.0, ramp_exponent=2.0, ramp_parallel=20.0, upstream=600.0,
            downstream=300.0, view=(-180.0, 240.0), speed_limit=100 / 3.6, ramp_speed=60 / 3.6,
            utm_origin=(293_402.41, 5_627_055.93), location_offset=(95.0, 150.0), heading=2.4,
        ),
    )
}
"""The on-ramp sites of the default benchmark."""


@dataclass(frozen=True)
class InterchangeSite(_SiteBase):
    """A site whose auxiliary lane beside the rightmost main lane continues into an off-ramp.

    ``weaving``: a slip road joins at ``s = 0`` and feeds the auxiliary lane, which leaves as the
    off-ramp at ``s = aux_length``. ``exit``: a deceleration lane widens over ``taper_length``
    metres before ``s = 0`` and leaves as the off-ramp at ``s = aux_length``.

    Attributes:
        location_id: levelX ``locationId``.
        name: short name, used in file names.
        kind: ``weaving`` or ``exit``.
        n_main_lanes: lanes of the main carriageway (without the auxiliary lane).
        lane_width: lane width [m].
        main_radius: radius [m] of the main carriageway (``inf`` for straight; negative curves right).
        aux_length: length [m] of the auxiliary (weaving or full-width deceleration) lane from ``s = 0``.
        taper_length: length [m] of the deceleration lane's taper before ``s = 0`` (``exit``; 0 otherwise).
        ramp_length: longitudinal extent [m] of the slip road before ``s = 0`` (``weaving``; 0 otherwise).
        ramp_offset: lateral distance [m] between slip road and auxiliary lane at the slip road's start.
        ramp_exponent: shape exponent of the slip road (higher bends more near its start).
        ramp_parallel: length [m] over which the slip road runs parallel before ``s = 0``.
        exit_length: longitudinal extent [m] of the off-ramp after ``s = aux_length``.
        exit_offset: lateral distance [m] between the off-ramp's end and the auxiliary lane.
        exit_exponent: shape exponent of the off-ramp (higher bends more near its end).
        exit_parallel: length [m] over which the off-ramp runs parallel after ``s = aux_length``.
        upstream: main carriageway simulated before ``s = 0`` (the taper included) [m].
        downstream: main carriageway simulated after the auxiliary lane [m].
        view: ``(s_min, s_max)`` [m] of the recorded area.
        speed_limit: main carriageway speed limit [m/s].
        ramp_speed: slip road speed limit [m/s] (``weaving``).
        exit_speed: off-ramp speed limit [m/s].
        exit_share: share of the main carriageway's vehicles that take the off-ramp (``weaving``;
            at an ``exit`` site the off-ramp demand is the traffic's ``ramp_flow``).
        ramp_exit_share: share of the slip road's vehicles that take the off-ramp (``weaving``).
        lc_strategic: SUMO's ``lcStrategic`` of this site's drivers (1 at the on-ramp sites): how
            far ahead they start the lane changes their route needs, as signposting does.
        utm_origin: ``(xUtmOrigin, yUtmOrigin)`` [m], UTM zone 32N.
        location_offset: offset [m] of ``latLocation``/``lonLocation`` from the UTM origin.
        heading: direction [rad] of the main carriageway at ``s = 0`` in local coordinates.
    """

    location_id: int
    name: str
    kind: Literal["weaving", "exit"]
    n_main_lanes: int
    lane_width: float
    main_radius: float
    aux_length: float
    taper_length: float
    ramp_length: float
    ramp_offset: float
    ramp_exponent: float
    ramp_parallel: float
    exit_length: float
    exit_offset: float
    exit_exponent: float
    exit_parallel: float
    upstream: float
    downstream: float
    view: tuple[float, float]
    speed_limit: float
    ramp_speed: float
    exit_speed: float
    exit_share: float
    ramp_exit_share: float
    lc_strategic: float
    utm_origin: tuple[float, float]
    location_offset: tuple[float, float]
    heading: float

    @property
    def has_slip_road(self) -> bool:
        """Whether a slip road joins the auxiliary lane (``weaving``)."""
        return self.kind == "weaving"

    @property
    def main_end(self) -> float:
        """``s`` [m] where the simulated main carriageway ends."""
        return self.aux_length + self.downstream

    def exit_centre_frenet(self) -> tuple[np.ndarray, np.ndarray]:
        """Off-ramp centre line as ``(s, d)`` [m] in the main frame, from ``s = aux_length`` to its end."""
        return _diverging_centre(
            self.aux_length, self.exit_length, self.exit_offset, self.exit_exponent, self.exit_parallel,
            self.aux_lane_d, False,
        )


AnySite = Site | InterchangeSite

INTERCHANGE_SITES: dict[str, InterchangeSite] = {
    site.name: site
    for site in (
        InterchangeSite(
            location_id=4, name="weaving", kind="weaving", n_main_lanes=2, lane_width=3.5,
            main_radius=-1100.0, aux_length=380.0, taper_length=0.0,
            ramp_length=280.0, ramp_offset=32.0, ramp_exponent=2.2, ramp_parallel=25.0,
            exit_length=300.0, exit_offset=38.0, exit_exponent=2.0, exit_parallel=15.0,
            upstream=650.0, downstream=340.0, view=(-200.0, 600.0),
            speed_limit=100 / 3.6, ramp_speed=70 / 3.6, exit_speed=70 / 3.6, exit_share=0.15, ramp_exit_share=0.25,
            lc_strategic=2.0,
            utm_origin=(299_871.36, 5_631_204.77), location_offset=(-160.0, -120.0), heading=0.8,
        ),
        InterchangeSite(
            location_id=5, name="exit", kind="exit", n_main_lanes=3, lane_width=3.75,
            main_radius=900.0, aux_length=230.0, taper_length=60.0,
            ramp_length=0.0, ramp_offset=0.0, ramp_exponent=2.0, ramp_parallel=0.0,
            exit_length=320.0, exit_offset=46.0, exit_exponent=2.4, exit_parallel=10.0,
            upstream=750.0, downstream=360.0, view=(-260.0, 440.0),
            speed_limit=120 / 3.6, ramp_speed=80 / 3.6, exit_speed=80 / 3.6, exit_share=0.0, ramp_exit_share=0.0,
            lc_strategic=4.0,
            utm_origin=(305_540.93, 5_625_318.40), location_offset=(210.0, 130.0), heading=-2.6,
        ),
    )
}
"""Interchange sites: not in the default benchmark, part of the extended one."""

ALL_SITES: dict[str, AnySite] = {**SITES, **INTERCHANGE_SITES}
"""Every site the generator knows, by name."""


@dataclass(frozen=True)
class Bottleneck:
    """A capacity drop on the main carriageway downstream of the recorded area.

    From ``s = start`` to the end of the simulated road the carriageway has ``lanes`` lanes (its
    rightmost lanes end there, so their vehicles change lanes to the left before it) and the
    speed limit ``speed``, as at a work zone. Above its capacity the queue grows upstream into
    the recorded area.

    Attributes:
        start: main-frame ``s`` [m] where the bottleneck begins (beyond the site's map).
        lanes: lanes through the bottleneck (at most the site's ``n_main_lanes``).
        speed: speed limit [m/s] through the bottleneck.
    """

    start: float
    lanes: int
    speed: float


@dataclass(frozen=True)
class DrawnSite(Site):
    """An on-ramp site whose parameters were drawn from ranges (see :mod:`povl.sim.random_sites`).

    It is a :class:`Site` in every respect (network, map and site file are built the same way),
    with an optional downstream :class:`Bottleneck`.

    Attributes:
        bottleneck: the capacity drop beyond the recorded area, or ``None``.
    """

    bottleneck: Bottleneck | None = None
