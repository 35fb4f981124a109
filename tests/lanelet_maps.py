"""Hand-built lanelet2 maps of highway sites, each with the lanelet roles it is built with.

Every map is drawn in the Frenet frame of a carriageway reference line (straight or of constant
curvature): a lane is a strip between two lateral lines ``d(s)`` and is cut along ``s`` into
lanelets. As in real maps, adjacent lanelets cut at the same ``s`` share their boundary linestring,
consecutive lanelets share their end and start points, lines between lanes are dashed and road
edges are solid (or a road border), so lanelet2's routing graph links them. Ramps are single-lane
roads that leave or join the carriageway at an angle; acceleration lanes end with a taper and
deceleration lanes start with one (a lane gain, an on-ramp that goes on as a new main lane, has
none). Roads beyond the ramps (a connector, an off-ramp that splits into two lanes) are drawn from
the lines of a ramp in each map's own function.

Each map is written to an ``.osm`` file with lanelet2's writer (UTM projection, as the levelX
maps), read back with ``lanelet2.io.loadRobust`` and returned as the reader gives it, together
with its truth: the :class:`~povl.road.site.SiteLanelets` it was built with. Lengths are in metres.
"""

from __future__ import annotations

import math
import random
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import cache
from itertools import count, pairwise
from pathlib import Path
from typing import Any, NamedTuple

import lanelet2
from lanelet2.core import Lanelet, LaneletMap, LineString3d, Point3d

from povl.data.lanelet_io import local_projector
from povl.road.site import CarriagewayLanelets, RampKind, RampLanelets, SiteLanelets

UTM_ORIGIN = (300_000.0, 5_650_000.0)  # [m] UTM zone 32N, near the German levelX locations
POINT_SPACING_M = 10.0
MAX_LANELET_LENGTH_M = 200.0
TAPER_M = 40.0
RAMP_LENGTH_M = 150.0  # along s, over which a ramp moves RAMP_OFFSET_M away from the carriageway
RAMP_OFFSET_M = 30.0

Tags = dict[str, str]

LANELET_TAGS: Tags = {"type": "lanelet", "subtype": "highway", "location": "nonurban", "one_way": "yes"}
THIN_DASHED: Tags = {"type": "line_thin", "subtype": "dashed"}
THIN_SOLID: Tags = {"type": "line_thin", "subtype": "solid"}
THICK_DASHED: Tags = {"type": "line_thick", "subtype": "dashed"}
THICK_SOLID: Tags = {"type": "line_thick", "subtype": "solid"}
ROAD_BORDER: Tags = {"type": "road_border"}
CURBSTONE: Tags = {"type": "curbstone", "subtype": "high"}
VIRTUAL: Tags = {"type": "virtual"}


class MapCase(NamedTuple):
    """A map as the reader gives it, the lanelet roles it was built with (``None``: ambiguous) and
    the ids of the lanelets that are deliberately in no role."""

    lanelet_map: Any
    truth: SiteLanelets | None
    no_role: frozenset[int] = frozenset()


# --------------------------------------------------------------------------------------------
# Geometry and drawing


@dataclass(frozen=True)
class Frame:
    """A reference line of constant curvature used as a Frenet frame.

    Attributes:
        name: identifies the frame (points are shared only within one frame).
        origin: local map ``(x, y)`` [m] of ``s = 0, d = 0``.
        heading: direction [rad] of the line at ``s = 0`` (0 = east).
        curvature: [1/m]; 0 for a straight line, > 0 curving left.
    """

    name: str
    origin: tuple[float, float] = (0.0, 0.0)
    heading: float = 0.0
    curvature: float = 0.0

    def xy(self, s: float, d: float) -> tuple[float, float]:
        """Local map coordinates [m] of the point ``s`` along and ``d`` left of the line [m]."""
        ox, oy = self.origin
        h, k = self.heading, self.curvature
        if k == 0.0:
            return ox + s * math.cos(h) - d * math.sin(h), oy + s * math.sin(h) + d * math.cos(h)
        r = 1.0 / k
        cx, cy = ox - r * math.sin(h), oy + r * math.cos(h)
        a = h + k * s
        return cx + (r - d) * math.sin(a), cy - (r - d) * math.cos(a)

    def reversed(self, name: str, s_end: float, d_offset: float) -> Frame:
        """The frame of the line ``d_offset`` [m] left of this one, run backwards from ``s_end`` [m]."""
        heading = self.heading + self.curvature * s_end + math.pi
        curvature = 0.0 if self.curvature == 0.0 else -1.0 / (1.0 / self.curvature - d_offset)
        return Frame(name, self.xy(s_end, d_offset), heading, curvature)

    def length_at(self, s: float, d_offset: float) -> float:
        """Length [m] of the line ``d_offset`` [m] left of this one between ``s = 0`` and ``s``."""
        return s * (1.0 - self.curvature * d_offset)


@dataclass(frozen=True)
class Line:
    """A lateral line of a frame: a lane boundary ``d(s)`` [m] and the tags of each of its pieces.

    Attributes:
        key: identifies the line within its frame and drawing (pieces over the same ``s`` range
            of the same line are one linestring).
        d: lateral position [m] at ``s`` [m].
        tags: linestring attributes of the piece ``[s0, s1]`` [m].
    """

    key: str
    d: Callable[[float], float]
    tags: Callable[[float, float], Tags]


def constant(value: float) -> Callable[[float], float]:
    """``d(s) = value`` [m]."""
    return lambda _s: value


def fixed(tags: Tags) -> Callable[[float, float], Tags]:
    """The same tags on every piece of a line."""
    return lambda _s0, _s1: tags


class MapBuilder:
    """Lanelets drawn from lateral lines in frames; writes the map and reads it back.

    Points are shared by position within one frame and drawing, linestrings by line and ``s``
    range, so lanelets drawn from the same line over the same range share their boundary, and
    consecutive lanelets share their end and start points. A *drawing* other than the default
    draws its lines separately (as a map whose lanes were digitised one by one).

    Args:
        lanelet_id_seed: shuffle the lanelet ids with this seed (real maps number lanelets in no
            particular order); ``None`` numbers them in the order they are drawn.
    """

    def __init__(self, lanelet_id_seed: int | None = None) -> None:
        pool = list(range(100, 1000))
        if lanelet_id_seed is not None:
            random.Random(lanelet_id_seed).shuffle(pool)
        self._lanelet_ids: Iterator[int] = iter(pool)
        self._other_ids = count(1000)
        self._points: dict[tuple[str, str, float, float], Point3d] = {}
        self._linestrings: dict[tuple[str, str, str, float, float], tuple[LineString3d, Tags]] = {}
        self.lanelet_map = LaneletMap()

    def _point(self, frame: Frame, drawing: str, s: float, d: float) -> Point3d:
        key = (frame.name, drawing, round(s, 3) + 0.0, round(d, 3) + 0.0)
        if key not in self._points:
            x, y = frame.xy(s, d)
            self._points[key] = Point3d(next(self._other_ids), x, y, 0.0)
        return self._points[key]

    def _linestring(self, frame: Frame, drawing: str, line: Line, s0: float, s1: float) -> LineString3d:
        key = (frame.name, drawing, line.key, s0, s1)
        tags = line.tags(s0, s1)
        if key in self._linestrings:
            linestring, known = self._linestrings[key]
            assert known == tags, f"line {line.key} over [{s0}, {s1}] drawn with two sets of tags"
            return linestring
        inner = [k * POINT_SPACING_M for k in range(math.floor(s0 / POINT_SPACING_M) + 1,
                                                      math.ceil(s1 / POINT_SPACING_M))]
        stations = [s0, *(s for s in inner if s0 + 1.0 < s < s1 - 1.0), s1]
        linestring = LineString3d(next(self._other_ids), [self._point(frame, drawing, s, line.d(s)) for s in stations])
        for k, v in tags.items():
            linestring.attributes[k] = v
        self._linestrings[key] = (linestring, tags)
        return linestring

    def strip(self, frame: Frame, left: Line, right: Line, cuts: list[float], drawing: str = "") -> list[int]:
        """Lanelets between ``right`` and ``left``, one per consecutive pair of ``cuts`` [m]; their ids."""
        ids = []
        for s0, s1 in pairwise(cuts):
            lanelet = Lanelet(next(self._lanelet_ids), self._linestring(frame, drawing, left, s0, s1),
                              self._linestring(frame, drawing, right, s0, s1))
            for k, v in LANELET_TAGS.items():
                lanelet.attributes[k] = v
            self.lanelet_map.add(lanelet)
            ids.append(lanelet.id)
        return ids

    def write(self, path: Path) -> None:
        """Write the map as a lanelet2 ``.osm`` file (UTM projection about ``UTM_ORIGIN``)."""
        lanelet2.io.write(str(path), self.lanelet_map, local_projector(*UTM_ORIGIN))

    def load(self, rewrite: Callable[[Path], None] | None = None) -> Any:
        """The map as a reader gets it from the written file (after ``rewrite`` edits the file)."""
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / "map.osm"
            self.write(path)
            if rewrite is not None:
                rewrite(path)
            return read_map(path)


def read_map(path: Path) -> Any:
    """Read a lanelet2 ``.osm`` file the way povl does (``loadRobust``, UTM about ``UTM_ORIGIN``)."""
    lanelet_map, errors = lanelet2.io.loadRobust(str(path), local_projector(*UTM_ORIGIN))
    assert not errors, errors
    return lanelet_map


# --------------------------------------------------------------------------------------------
# Carriageways and ramps


@dataclass(frozen=True)
class LineStyle:
    """The tags of each kind of line of a map.

    Attributes:
        between_lanes: between two main lanes.
        beside_aux: between the rightmost main lane and an acceleration, deceleration or
            auxiliary lane.
        right_edge, left_edge: the carriageway's edges where no auxiliary lane lies beside it.
        aux_edge: the right edge of an auxiliary lane.
        ramp_left, ramp_right: the edges of a single-lane ramp.
        ramp_right_exit: the right edge of an off-ramp (``None``: ``ramp_right``).
        gore_tip: the left edge of the ramp lanelet that touches the carriageway, where the
            gore's markings end (``None``: ``ramp_left``).
    """

    between_lanes: Tags = field(default_factory=lambda: THIN_DASHED)
    beside_aux: Tags = field(default_factory=lambda: THIN_DASHED)
    right_edge: Tags = field(default_factory=lambda: THIN_SOLID)
    left_edge: Tags = field(default_factory=lambda: THIN_SOLID)
    aux_edge: Tags = field(default_factory=lambda: THIN_SOLID)
    ramp_left: Tags = field(default_factory=lambda: THIN_SOLID)
    ramp_right: Tags = field(default_factory=lambda: THIN_SOLID)
    ramp_right_exit: Tags | None = None
    gore_tip: Tags | None = None


PLAIN = LineStyle()
# German motorway markings as levelX/exiD maps tag them: thin dashed lane lines, a thick dashed
# line beside acceleration and deceleration lanes, thick solid edge lines, road borders and kerbs
# at the outer edges of ramps, and no marking (virtual) at the tip of the gore.
EXID = LineStyle(
    between_lanes=THIN_DASHED, beside_aux=THICK_DASHED, right_edge=THICK_SOLID, left_edge=THICK_SOLID,
    aux_edge=ROAD_BORDER, ramp_left=THICK_SOLID, ramp_right=ROAD_BORDER, ramp_right_exit=CURBSTONE,
    gore_tip=VIRTUAL,
)


@dataclass(frozen=True)
class RampRoad:
    """Geometry of a single-lane on- or off-ramp.

    Attributes:
        pieces: lengths along ``s`` [m] of its lanelets, from the carriageway outwards.
        offset: lateral distance [m] it moves away from the auxiliary lane.
        smooth: ``True``: it ends parallel to the carriageway (to continue into a connector);
            ``False``: it leaves at an angle (quadratic ``d(s)``).
        span: extent along ``s`` [m] over which it moves ``offset`` away (``None``: its length);
            beyond it a smooth road runs on parallel to the carriageway.
    """

    pieces: tuple[float, ...] = (75.0, 75.0)
    offset: float = RAMP_OFFSET_M
    smooth: bool = False
    span: float | None = None

    @property
    def length(self) -> float:
        """Extent [m] along ``s``."""
        return sum(self.pieces)

    @property
    def departure(self) -> float:
        """Extent [m] along ``s`` over which it moves ``offset`` away."""
        return self.length if self.span is None else self.span

    def shape(self, u: float) -> tuple[float, float]:
        """Lateral departure as a fraction of ``offset`` and its derivative at ``u = distance / departure``."""
        if self.smooth:
            u = min(u, 1.0)
            return 3.0 * u * u - 2.0 * u**3, 6.0 * u - 6.0 * u * u
        return u * u, 2.0 * u


@dataclass(frozen=True)
class RampPlan:
    """A ramp beside the rightmost main lane.

    Attributes:
        kind: ``entry``, ``weaving`` or ``exit``.
        start: ``s`` [m] where its auxiliary lane starts (entry, weaving: where the on-ramp joins).
        end: ``s`` [m] where its auxiliary lane ends (entry: the end of the taper; exit, weaving:
            where the off-ramp leaves).
        slip: the on-ramp (entry, weaving).
        exit: the off-ramp (exit, weaving).
        lane_cuts: where its auxiliary lane is cut (``None``: where the main lanes are).
        tapered: ``False``: its auxiliary lane has no taper (a lane that runs on to the map's edge,
            or from it).
    """

    kind: RampKind
    start: float
    end: float
    slip: RampRoad | None = None
    exit: RampRoad | None = None
    lane_cuts: tuple[float, ...] | None = None
    tapered: bool = True

    @property
    def taper_in(self) -> float:
        """Length [m] of the taper at the start (deceleration lane)."""
        return TAPER_M if self.kind == "exit" and self.tapered else 0.0

    @property
    def taper_out(self) -> float:
        """Length [m] of the taper at the end (acceleration lane)."""
        return TAPER_M if self.kind == "entry" and self.tapered else 0.0

    def events(self) -> list[float]:
        """Where the main lanes must be cut [m] to share their boundary with the auxiliary lane."""
        return [self.start, self.start + self.taper_in, self.end - self.taper_out, self.end]


def entry(join: float, accel: float = 250.0, slip: RampRoad | None = None) -> RampPlan:
    """An on-ramp joining at ``join`` [m] into an acceleration lane of ``accel`` [m] plus its taper."""
    return RampPlan("entry", join, join + accel + TAPER_M, slip=slip or RampRoad())


def lane_gain(join: float, end: float, slip: RampRoad | None = None) -> RampPlan:
    """An on-ramp joining at ``join`` [m] into a new lane with no taper that runs on to ``end`` [m]
    (the map's edge); the map's truth makes that lane the rightmost main lane."""
    return RampPlan("entry", join, end, slip=slip or RampRoad(), tapered=False)


def lane_drop_exit(leave: float, exit: RampRoad | None = None) -> RampPlan:
    """A lane with no taper from the map's upstream edge that leads into an off-ramp at ``leave`` [m]
    (a lane drop into an exit); the map's truth makes that lane the rightmost main lane."""
    return RampPlan("exit", 0.0, leave, exit=exit or RampRoad(), tapered=False)


def weaving(join: float, leave: float, slip: RampRoad | None = None, exit: RampRoad | None = None) -> RampPlan:
    """An on-ramp at ``join`` [m] into an auxiliary lane that leaves as an off-ramp at ``leave`` [m]."""
    return RampPlan("weaving", join, leave, slip=slip or RampRoad(), exit=exit or RampRoad())


def exit_ramp(taper: float, leave: float, exit: RampRoad | None = None) -> RampPlan:
    """A deceleration lane whose taper starts at ``taper`` [m], leaving as an off-ramp at ``leave`` [m]."""
    return RampPlan("exit", taper, leave, exit=exit or RampRoad())


@dataclass
class BuiltCarriageway:
    """Lanelet ids of a drawn carriageway: main lanes rightmost first, ramps in driving order."""

    main_lanes: list[list[int]]
    ramps: list[tuple[RampKind, list[int], list[int], list[int]]] = field(default_factory=list)


@dataclass
class Carriageway:
    """A carriageway of ``n_lanes`` main lanes of ``width`` [m] over ``0 <= s <= length`` [m].

    The rightmost lane's right edge is ``d = 0``; auxiliary lanes lie in ``-width <= d <= 0``.

    Attributes:
        drop: ``("right" | "left", s)``: the rightmost or leftmost lane ends at ``s`` [m] with a
            taper of ``TAPER_M`` (a lane drop).
        lane_cuts: per main lane, where it is cut [m] (default: at every ramp event, no lanelet
            longer than ``MAX_LANELET_LENGTH_M``).
        separate_drawings: draw every lane (and every ramp) on its own, sharing no point or
            linestring with its neighbours.
    """

    frame: Frame
    n_lanes: int
    width: float
    length: float
    ramps: list[RampPlan] = field(default_factory=list)
    style: LineStyle = PLAIN
    drop: tuple[str, float] | None = None
    lane_cuts: dict[int, list[float]] | None = None
    separate_drawings: bool = False

    def lane_extent(self, k: int) -> tuple[float, float]:
        """``s`` range [m] where main lane ``k`` exists (its taper included)."""
        if self.drop is not None:
            side, s = self.drop
            if (side == "right" and k == 0) or (side == "left" and k == self.n_lanes - 1):
                return 0.0, s + TAPER_M
        return 0.0, self.length

    def main_cuts(self) -> list[float]:
        """Default cuts [m] of the main lanes: every event, pieces no longer than the maximum."""
        events = {0.0, self.length, *(e for r in self.ramps for e in r.events())}
        if self.drop is not None:
            events |= {self.drop[1], self.drop[1] + TAPER_M}
        edges = sorted(e for e in events if 0.0 <= e <= self.length)
        cuts = [edges[0]]
        for a, b in pairwise(edges):
            n = max(1, math.ceil((b - a) / MAX_LANELET_LENGTH_M - 1e-9))
            cuts.extend(a + (b - a) * i / n for i in range(1, n + 1))
        return cuts

    def _exists(self, k: int, s: float) -> bool:
        if not 0 <= k < self.n_lanes:
            return False
        lo, hi = self.lane_extent(k)
        return lo <= s <= hi

    def _beside_aux(self, s0: float, s1: float) -> bool:
        return any(r.start < s1 and s0 < r.end for r in self.ramps)

    def _boundary_tags(self, j: int, s0: float, s1: float) -> Tags:
        """Tags of the piece ``[s0, s1]`` of main boundary ``j`` (between lanes ``j - 1`` and ``j``)."""
        mid = 0.5 * (s0 + s1)
        right, left = self._exists(j - 1, mid), self._exists(j, mid)
        if right and left:
            return self.style.between_lanes
        if left:
            return self.style.beside_aux if j == 0 and self._beside_aux(s0, s1) else self.style.right_edge
        return self.style.left_edge

    def _boundary_d(self, j: int) -> Callable[[float], float]:
        w, n = self.width, self.n_lanes
        if self.drop is not None:
            side, s_drop = self.drop
            if side == "right" and j == 0:
                return lambda s: w * min(1.0, max(0.0, (s - s_drop) / TAPER_M))
            if side == "left" and j == n:
                return lambda s: n * w - w * min(1.0, max(0.0, (s - s_drop) / TAPER_M))
        return constant(j * w)

    def boundary(self, j: int) -> Line:
        """Main boundary ``j``: 0 the right edge, ``n_lanes`` the left edge."""
        return Line(f"b{j}", self._boundary_d(j), lambda s0, s1: self._boundary_tags(j, s0, s1))

    def _drawing(self, what: str) -> str:
        return what if self.separate_drawings else ""

    def build(self, builder: MapBuilder) -> BuiltCarriageway:
        """Draw the main lanes, then every ramp; their lanelet ids."""
        cuts = self.main_cuts()
        lanes = []
        for k in range(self.n_lanes):
            lo, hi = self.lane_extent(k)
            own = self.lane_cuts[k] if self.lane_cuts else cuts
            lane_cuts = [c for c in own if lo <= c <= hi]
            lanes.append(builder.strip(self.frame, self.boundary(k + 1), self.boundary(k), lane_cuts,
                                       self._drawing(f"lane{k}")))
        built = BuiltCarriageway(lanes)
        for index, ramp in sorted(enumerate(self.ramps), key=lambda item: item[1].start):
            built.ramps.append(self._build_ramp(builder, index, ramp, cuts))
        return built

    def _aux_right(self, index: int, ramp: RampPlan) -> Line:
        w = self.width

        def d(s: float) -> float:
            if ramp.taper_in and s < ramp.start + ramp.taper_in:
                return -w * (s - ramp.start) / ramp.taper_in
            if ramp.taper_out and s > ramp.end - ramp.taper_out:
                return -w * (ramp.end - s) / ramp.taper_out
            return -w

        return Line(f"aux{index}-right", d, fixed(self.style.aux_edge))

    def _build_ramp(self, builder: MapBuilder, index: int, ramp: RampPlan,
                    main_cuts: list[float]) -> tuple[RampKind, list[int], list[int], list[int]]:
        drawing = self._drawing(f"ramp{index}")
        own = list(ramp.lane_cuts) if ramp.lane_cuts else main_cuts
        aux_cuts = [c for c in own if ramp.start <= c <= ramp.end]
        lane = builder.strip(self.frame, self.boundary(0), self._aux_right(index, ramp), aux_cuts, drawing)
        slip = self._ramp_road(builder, f"slip{index}", ramp.slip, ramp.start, -1.0, drawing) if ramp.slip else []
        out = self._ramp_road(builder, f"exit{index}", ramp.exit, ramp.end, 1.0, drawing) if ramp.exit else []
        return ramp.kind, slip, lane, out

    def _ramp_road(self, builder: MapBuilder, key: str, road: RampRoad, s_junction: float, direction: float,
                   drawing: str) -> list[int]:
        """A single-lane ramp meeting the auxiliary lane at ``s_junction`` [m].

        ``direction`` is -1 for an on-ramp (upstream of the junction), +1 for an off-ramp.
        """
        half = 0.5 * self.width

        def left_tags(s0: float, s1: float) -> Tags:
            at_junction = min(abs(s0 - s_junction), abs(s1 - s_junction)) < 1e-6
            return self.style.gore_tip if at_junction and self.style.gore_tip else self.style.ramp_left

        right_tags = self.style.ramp_right
        if direction > 0 and self.style.ramp_right_exit:
            right_tags = self.style.ramp_right_exit
        stations = [s_junction]
        for piece in road.pieces:
            stations.append(stations[-1] + direction * piece)
        if direction < 0:
            stations.reverse()
        left = self.ramp_line(f"{key}-left", road, s_junction, direction, constant(half), left_tags)
        right = self.ramp_line(f"{key}-right", road, s_junction, direction, constant(-half), fixed(right_tags))
        return builder.strip(self.frame, left, right, stations, drawing)

    def ramp_line(self, key: str, road: RampRoad, s_junction: float, direction: float,
                  lateral: Callable[[float], float], tags: Callable[[float, float], Tags]) -> Line:
        """The line ``lateral(s)`` [m] left of the centre of a ramp road meeting the auxiliary lane at
        ``s_junction`` [m], measured across the road (``direction`` as for :meth:`_ramp_road`)."""
        half = 0.5 * self.width

        def d(s: float) -> float:
            f, df = road.shape(direction * (s - s_junction) / road.departure)
            slope = road.offset * df / road.departure
            return -half - road.offset * f + lateral(s) * math.sqrt(1.0 + slope * slope)

        return Line(key, d, tags)


# --------------------------------------------------------------------------------------------
# Truth


def carriageway_truth(built: BuiltCarriageway, name: str) -> CarriagewayLanelets:
    """The roles of a drawn carriageway, its ramps named ``<kind>-<n>`` in driving order."""
    counts: dict[str, int] = {}
    ramps = []
    for kind, slip, lane, out in built.ramps:
        counts[kind] = counts.get(kind, 0) + 1
        ramps.append(RampLanelets(f"{kind}-{counts[kind]}", kind, slip, lane, out))
    return CarriagewayLanelets(name, built.main_lanes, ramps)


def site_truth(carriageways: list[BuiltCarriageway]) -> SiteLanelets:
    """Carriageways ordered by the smallest lanelet id among their main lanes, named ``carriageway-<k>``."""
    ordered = sorted(carriageways, key=lambda c: min(i for lane in c.main_lanes for i in lane))
    return SiteLanelets([carriageway_truth(c, f"carriageway-{k}") for k, c in enumerate(ordered)])


def renumbered(site: SiteLanelets, ids: dict[int, int]) -> SiteLanelets:
    """``site`` with every lanelet id replaced through ``ids``."""
    def new(values: list[int]) -> list[int]:
        return [ids[v] for v in values]

    return SiteLanelets([
        CarriagewayLanelets(c.name, [new(lane) for lane in c.main_lanes],
                            [RampLanelets(r.name, r.kind, new(r.slip_road), new(r.lane), new(r.exit_road))
                             for r in c.ramps])
        for c in site.carriageways
    ])


# --------------------------------------------------------------------------------------------
# The maps


@cache
def weaving_exit_two_entries() -> MapCase:
    """Three lanes on a gentle left curve (R = 2000 m) with, in driving order: an entry, a weaving
    section (400 m auxiliary lane), an exit with a deceleration lane and a second entry."""
    cw = Carriageway(
        Frame("main", heading=0.3, curvature=1.0 / 2000.0), n_lanes=3, width=3.75, length=2050.0,
        ramps=[
            entry(150.0, slip=RampRoad((60.0, 70.0, 70.0))),
            weaving(600.0, 1000.0),
            exit_ramp(1150.0, 1350.0),
            entry(1700.0),
        ],
    )
    builder = MapBuilder(lanelet_id_seed=1)
    built = cw.build(builder)
    return MapCase(builder.load(), site_truth([built]))


@cache
def both_carriageways() -> MapCase:
    """Two carriageways of two lanes driving in opposite directions on a right curve (R = 800 m),
    3 m apart, each with an entry on its own right side."""
    width, median, length = 3.75, 3.0, 700.0
    main = Frame("north", origin=(50.0, -20.0), heading=1.2, curvature=-1.0 / 800.0)
    far_edge = 2 * width + median + 2 * width  # the opposite carriageway's right edge, in the main frame
    opposite = main.reversed("south", length, far_edge)
    forward = Carriageway(main, 2, width, length, ramps=[entry(250.0, accel=200.0)])
    backward = Carriageway(opposite, 2, width, main.length_at(length, far_edge), ramps=[entry(300.0, accel=200.0)])
    builder = MapBuilder(lanelet_id_seed=2)
    built_backward = backward.build(builder)
    built_forward = forward.build(builder)
    return MapCase(builder.load(), site_truth([built_forward, built_backward]))


@cache
def odd_splits() -> MapCase:
    """Two lanes and an entry whose lanes are cut at different places and drawn separately (no
    shared boundary, so no left/right relation in the routing graph); a slip road of short lanelets."""
    ramp = RampPlan("entry", 150.0, 420.0, slip=RampRoad((25.0, 35.0, 30.0, 40.0, 20.0)),
                    lane_cuts=(150.0, 230.0, 330.0, 380.0, 420.0))
    cw = Carriageway(
        Frame("main", origin=(-200.0, 80.0), heading=-0.6), n_lanes=2, width=3.5, length=520.0, ramps=[ramp],
        lane_cuts={0: [0.0, 70.0, 180.0, 260.0, 410.0, 520.0], 1: [0.0, 120.0, 300.0, 520.0]},
        separate_drawings=True,
    )
    builder = MapBuilder(lanelet_id_seed=3)
    built = cw.build(builder)
    return MapCase(builder.load(), site_truth([built]))


def share_ids_across_kinds(path: Path) -> dict[int, int]:
    """Renumber nodes, ways and relations of an ``.osm`` file each from 1 (so a node, a way and a
    relation share ids, as in real levelX maps), keeping every reference; old to new relation ids."""
    tree = ET.parse(path)
    root = tree.getroot()
    new_ids: dict[str, dict[str, str]] = {}
    for kind in ("node", "way", "relation"):
        new_ids[kind] = {element.get("id", ""): str(i + 1) for i, element in enumerate(root.iter(kind))}
    for element in root:
        if element.tag in new_ids:
            element.set("id", new_ids[element.tag][element.get("id", "")])
        for nd in element.iter("nd"):
            nd.set("ref", new_ids["node"][nd.get("ref", "")])
        for member in element.iter("member"):
            member.set("ref", new_ids[member.get("type", "")][member.get("ref", "")])
    tree.write(path, encoding="UTF-8", xml_declaration=True)
    return {int(old): int(new) for old, new in new_ids["relation"].items()}


@cache
def node_way_shared_ids() -> MapCase:
    """A two-lane entry site whose file numbers nodes, ways and relations each from 1."""
    cw = Carriageway(Frame("main", heading=2.0), n_lanes=2, width=3.5, length=600.0, ramps=[entry(200.0)])
    builder = MapBuilder()
    built = cw.build(builder)
    relation_ids: dict[int, int] = {}

    def rewrite(path: Path) -> None:
        relation_ids.update(share_ids_across_kinds(path))

    lanelet_map = builder.load(rewrite)
    return MapCase(lanelet_map, renumbered(site_truth([built]), relation_ids))


def _entry_exit(style: LineStyle) -> MapCase:
    cw = Carriageway(
        Frame("main", origin=(120.0, 40.0), heading=-2.5, curvature=1.0 / 800.0), n_lanes=2, width=3.75,
        length=900.0, ramps=[entry(150.0), exit_ramp(560.0, 720.0)], style=style,
    )
    builder = MapBuilder(lanelet_id_seed=5)
    built = cw.build(builder)
    return MapCase(builder.load(), site_truth([built]))


@cache
def entry_exit() -> MapCase:
    """Two lanes on a left curve (R = 800 m), an entry and an exit, plainly tagged."""
    return _entry_exit(PLAIN)


@cache
def exid_line_types() -> MapCase:
    """The map of :func:`entry_exit` tagged as levelX/exiD maps are (thick dashed beside the
    auxiliary lanes, thick solid edges, road borders, kerbs, a virtual line at the gore tip)."""
    return _entry_exit(EXID)


@cache
def ramp_connector() -> MapCase:
    """Two lanes on a right curve (R = 1200 m); an exit's off-ramp runs through a connector into a
    downstream entry's slip road. The single-lane chain is split between ``exit_road`` and
    ``slip_road`` by path length to each auxiliary lane, measured to the lanelet's midpoint."""
    width, offset = 3.5, 30.0
    road = RampRoad((75.0, 75.0), offset, smooth=True)
    ex, en = exit_ramp(100.0, 300.0, exit=road), entry(1000.0, slip=road)
    frame = Frame("main", origin=(10.0, 10.0), heading=0.8, curvature=-1.0 / 1200.0)
    cw = Carriageway(frame, n_lanes=2, width=width, length=1400.0, ramps=[ex, en])
    builder = MapBuilder(lanelet_id_seed=6)
    built = cw.build(builder)
    far = -0.5 * width - offset
    connector_cuts = [450.0, 500.0, 550.0, 600.0, 850.0]  # lanelets of 50, 50, 50 and 250 m
    connector = builder.strip(frame, Line("conn-left", constant(far + 0.5 * width), fixed(THIN_SOLID)),
                              Line("conn-right", constant(far - 0.5 * width), fixed(THIN_SOLID)), connector_cuts)
    (exit_kind, _, decel, off), (entry_kind, on, accel, _) = built.ramps
    # path from the deceleration lane: off-ramp ~151 m, connector lanelet midpoints at ~176, 226,
    # 276 and 426 m; the whole chain is ~702 m, so the last connector lanelet is nearer the entry
    built.ramps = [(exit_kind, [], decel, [*off, *connector[:3]]), (entry_kind, [*connector[3:], *on], accel, [])]
    return MapCase(builder.load(), site_truth([built]))


@cache
def lane_drop() -> MapCase:
    """Three lanes whose rightmost lane ends with a taper at 350 m; no ramp."""
    cw = Carriageway(Frame("main", heading=0.1), n_lanes=3, width=3.5, length=700.0, drop=("right", 350.0))
    builder = MapBuilder(lanelet_id_seed=7)
    built = cw.build(builder)
    return MapCase(builder.load(), site_truth([built]))


@cache
def lane_drop_left() -> MapCase:
    """Three lanes whose leftmost lane ends with a taper at 300 m; no ramp."""
    cw = Carriageway(Frame("main", heading=-1.0), n_lanes=3, width=3.5, length=700.0, drop=("left", 300.0))
    builder = MapBuilder(lanelet_id_seed=8)
    built = cw.build(builder)
    return MapCase(builder.load(), site_truth([built]))


@cache
def two_lane_exit() -> MapCase:
    """Three lanes and an exit whose off-ramp splits, after one single-lane lanelet of 60 m, into two
    lanes side by side (a dashed line between them) that move 30 m away from the carriageway within
    150 m of the deceleration lane's end and run on, parallel to it, to the map's edge.

    The split is a fork: both lanes' first lanelets follow the single-lane lanelet, widening over
    30 m (no marking between them) until they share the dashed line. The off-ramp's chain stops
    where it splits, so the truth's ``exit_road`` is the single-lane lanelet only; the two-lane part
    (the fork and the two lanes) is deliberately in no role: it is neither part of the carriageway
    nor a carriageway of its own.
    """
    width, leave, length = 3.75, 500.0, 750.0
    half, fork, lane_cuts = 0.5 * width, (560.0, 590.0), [590.0, 670.0, 750.0]
    road = RampRoad((fork[0] - leave,), smooth=True, span=150.0)
    frame = Frame("main", origin=(-80.0, 30.0), heading=0.7)
    cw = Carriageway(frame, n_lanes=3, width=width, length=length, ramps=[exit_ramp(300.0, leave, exit=road)])
    builder = MapBuilder(lanelet_id_seed=10)
    built = cw.build(builder)
    style = cw.style
    right_edge = style.ramp_right_exit or style.ramp_right

    def line(key: str, lateral: Callable[[float], float], tags: Tags) -> Line:
        return cw.ramp_line(f"split-{key}", road, leave, 1.0, lateral, fixed(tags))

    def widening(start: float, end: float) -> Callable[[float], float]:
        return lambda s: start + (end - start) * (s - fork[0]) / (fork[1] - fork[0])

    forks = [
        *builder.strip(frame, line("fork-left-left", widening(half, width), style.ramp_left),
                       line("fork-left-right", widening(-half, 0.0), VIRTUAL), list(fork)),
        *builder.strip(frame, line("fork-right-left", widening(half, 0.0), VIRTUAL),
                       line("fork-right-right", widening(-half, -width), right_edge), list(fork)),
    ]
    middle = line("middle", constant(0.0), style.between_lanes)
    two_lanes = [
        *builder.strip(frame, line("left", constant(width), style.ramp_left), middle, lane_cuts),
        *builder.strip(frame, middle, line("right", constant(-width), right_edge), lane_cuts),
    ]
    return MapCase(builder.load(), site_truth([built]), frozenset([*forks, *two_lanes]))


@cache
def lane_gain_entry() -> MapCase:
    """Two lanes on a left curve (R = 1500 m); at 250 m a slip road joins as a new rightmost lane
    that runs on to the map's edge (a lane gain: three lanes downstream, no acceleration lane).
    The entry joins that main lane directly, so its ``lane`` is empty."""
    length = 650.0
    cw = Carriageway(Frame("main", origin=(30.0, -60.0), heading=-1.9, curvature=1.0 / 1500.0), n_lanes=2,
                     width=3.5, length=length, ramps=[lane_gain(250.0, length)])
    builder = MapBuilder(lanelet_id_seed=11)
    built = cw.build(builder)
    ((kind, slip, new_lane, _),) = built.ramps
    built.main_lanes.insert(0, new_lane)
    built.ramps = [(kind, slip, [], [])]
    return MapCase(builder.load(), site_truth([built]))


@cache
def lane_drop_exit_then_lane_gain() -> MapCase:
    """Three lanes on a left curve (R = 1000 m) whose rightmost lane leads straight into an off-ramp
    at 600 m (a lane drop into an exit: two lanes go on) and comes back at 1000 m, where a slip road
    joins as the rightmost lane again and runs on to the map's edge (a lane gain). Both pieces are
    one main lane with a gap; the ramps join and leave it directly, so their ``lane`` is empty."""
    length = 1400.0
    cw = Carriageway(Frame("main", origin=(-40.0, 20.0), heading=0.4, curvature=1.0 / 1000.0), n_lanes=2,
                     width=3.75, length=length, ramps=[lane_drop_exit(600.0), lane_gain(1000.0, length)])
    builder = MapBuilder(lanelet_id_seed=12)
    built = cw.build(builder)
    (exit_kind, _, dropped, off), (entry_kind, slip, gained, _) = built.ramps
    built.main_lanes.insert(0, [*dropped, *gained])
    built.ramps = [(exit_kind, [], [], off), (entry_kind, slip, [], [])]
    return MapCase(builder.load(), site_truth([built]))


@cache
def ambiguous() -> MapCase:
    """Two single-lane roads, 40 m apart at an angle: no multi-lane carriageway to derive."""
    builder = MapBuilder(lanelet_id_seed=9)
    for frame in (Frame("a", heading=0.2), Frame("b", origin=(0.0, 40.0), heading=0.5)):
        builder.strip(frame, Line("left", constant(1.75), fixed(THIN_SOLID)),
                      Line("right", constant(-1.75), fixed(ROAD_BORDER)), [0.0, 120.0, 250.0, 400.0])
    return MapCase(builder.load(), None)


MAPS: dict[str, Callable[[], MapCase]] = {
    "weaving_exit_two_entries": weaving_exit_two_entries,
    "both_carriageways": both_carriageways,
    "odd_splits": odd_splits,
    "node_way_shared_ids": node_way_shared_ids,
    "entry_exit": entry_exit,
    "exid_line_types": exid_line_types,
    "ramp_connector": ramp_connector,
    "lane_drop": lane_drop,
    "lane_drop_left": lane_drop_left,
    "two_lane_exit": two_lane_exit,
    "lane_gain_entry": lane_gain_entry,
    "lane_drop_exit_then_lane_gain": lane_drop_exit_then_lane_gain,
    "ambiguous": ambiguous,
}
