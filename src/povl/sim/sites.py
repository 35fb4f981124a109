"""Merge sites of the SUMO generator: geometry, speeds and where the virtual drone looks.

A site is a main carriageway (``n_main_lanes`` lanes to the right of a reference line that is the
carriageway's left edge) and a single-lane slip road that joins it through an acceleration
(merge) lane. All of its geometry is given in the Frenet frame of the main carriageway's left
edge: ``s`` [m] along the road with ``s = 0`` where the slip road meets the main carriageway, ``d``
[m] positive to the left. The slip road's centre line is ``d = d_merge - G * u**p`` with
``u = (s_parallel - s) / (L_ramp - s_parallel)`` on its approach, so it leaves the main road at an
angle and runs parallel to the acceleration lane for its last ``ramp_parallel`` metres.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from povl.road import ReferencePath

SAMPLE_SPACING_M = 2.0


@dataclass(frozen=True)
class Site:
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
    def merge_lane_d(self) -> float:
        """``d`` [m] of the acceleration lane's centre line."""
        return -(self.n_main_lanes + 0.5) * self.lane_width

    def main_lane_d(self, lane: int) -> float:
        """``d`` [m] of main lane ``lane`` (0 = rightmost)."""
        return -(self.n_main_lanes - lane - 0.5) * self.lane_width

    def main_path(self) -> ReferencePath:
        """Left edge of the main carriageway, sampled every ``SAMPLE_SPACING_M``; ``s = 0`` at the merge."""
        s_total = self.upstream + self.acceleration_length + self.downstream
        n = int(np.ceil(s_total / SAMPLE_SPACING_M)) + 1
        s = np.linspace(-self.upstream, self.acceleration_length + self.downstream, n)
        curvature = 0.0 if np.isinf(self.main_radius) else 1.0 / self.main_radius
        theta = self.heading + curvature * s
        if curvature == 0.0:
            x, y = s * np.cos(self.heading), s * np.sin(self.heading)
        else:
            x = (np.sin(theta) - np.sin(self.heading)) / curvature
            y = (np.cos(self.heading) - np.cos(theta)) / curvature
        return ReferencePath(np.stack([x, y], axis=1), s_origin=self.upstream)

    def ramp_centre_frenet(self) -> tuple[np.ndarray, np.ndarray]:
        """Slip road centre line as ``(s, d)`` [m] in the main frame, from its start to ``s = 0``."""
        n = int(np.ceil(self.ramp_length / SAMPLE_SPACING_M)) + 1
        s = np.linspace(-self.ramp_length, 0.0, n)
        u = np.clip((-self.ramp_parallel - s) / (self.ramp_length - self.ramp_parallel), 0.0, 1.0)
        d = self.merge_lane_d - self.ramp_offset * u**self.ramp_exponent
        return s, d

    def to_json(self) -> dict[str, object]:
        """Plain-JSON description (infinite radius written as ``null``)."""
        out = asdict(self)
        out["main_radius"] = None if np.isinf(self.main_radius) else self.main_radius
        return out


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
