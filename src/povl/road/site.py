"""The lanelet roles of a site (carriageways, main lanes, ramps) and the site file that names them.

The schema is documented in ``docs/site-file.md``: version 2 holds any number of carriageways,
each with its main lanes and its ramps (``entry``, ``weaving``, ``exit``); version 1 files (one
carriageway, one on-ramp, no ``schema_version``) still load.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from povl.errors import PovlInputError
from povl.road.polyline import line_points

SCHEMA_VERSION = 2
TOUCH_M = 1.0  # consecutive lanelets of a list start within this of where the one before ends
RAMP_KINDS = ("entry", "weaving", "exit")
RampKind = Literal["entry", "weaving", "exit"]


@dataclass(frozen=True)
class RampLanelets:
    """Lanelet ids of one ramp, each list in driving order.

    Attributes:
        name: e.g. ``entry-1``.
        kind: ``entry`` (on-ramp into an acceleration lane), ``weaving`` (on-ramp into an auxiliary
            lane that continues into an off-ramp) or ``exit`` (deceleration lane into an off-ramp).
        slip_road: the single-lane on-ramp before ``lane`` (entry, weaving).
        lane: the auxiliary lane beside the rightmost main lane (acceleration, weaving or
            deceleration lane); empty where a ramp joins or leaves a main lane directly.
        exit_road: the single-lane off-ramp after ``lane`` (exit, weaving).
    """

    name: str
    kind: RampKind
    slip_road: list[int] = field(default_factory=list)
    lane: list[int] = field(default_factory=list)
    exit_road: list[int] = field(default_factory=list)

    @property
    def lanelets(self) -> list[int]:
        """Every lanelet of the ramp."""
        return [*self.slip_road, *self.lane, *self.exit_road]


@dataclass(frozen=True)
class CarriagewayLanelets:
    """Lanelet ids of one carriageway.

    Attributes:
        name: e.g. ``carriageway-0``.
        main_lanes: one list per main lane, rightmost first, each in driving order.
        ramps: the carriageway's ramps in driving order.
    """

    name: str
    main_lanes: list[list[int]]
    ramps: list[RampLanelets] = field(default_factory=list)

    @property
    def lanelets(self) -> list[int]:
        """Every lanelet of the carriageway and its ramps."""
        return [i for lane in self.main_lanes for i in lane] + [i for r in self.ramps for i in r.lanelets]


@dataclass(frozen=True)
class SiteLanelets:
    """The lanelet roles of one map: its carriageways."""

    carriageways: list[CarriagewayLanelets]

    def to_json(self) -> dict[str, Any]:
        """The site file's content (schema version 2) as plain data."""
        return {
            "schema_version": SCHEMA_VERSION,
            "carriageways": [
                {
                    "name": c.name,
                    "main_lanes": [list(lane) for lane in c.main_lanes],
                    "ramps": [
                        {"name": r.name, "kind": r.kind, "slip_road": list(r.slip_road), "lane": list(r.lane),
                         "exit_road": list(r.exit_road)}
                        for r in c.ramps
                    ],
                }
                for c in self.carriageways
            ],
        }


def _ids(value: Any, where: str) -> list[int]:
    if value is None:
        return []
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise PovlInputError(f"site file: {where} must be a list of lanelet ids")
    return [int(v) for v in value]


def _mapping(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise PovlInputError(f"site file: {where} must be a mapping")
    return value


def _version_1(site: dict[str, Any]) -> SiteLanelets:
    for key in ("main_carriageway", "merge_lane", "slip_road"):
        if key not in site:
            raise PovlInputError(f"site file: missing key {key} (schema version 1)")
    main = _mapping(site["main_carriageway"], "main_carriageway")
    try:
        keys = sorted(main, key=lambda k: int(str(k).split("_")[-1]))
    except ValueError:
        raise PovlInputError("site file: main_carriageway keys must be lane_0, lane_1, ...") from None
    lanes = [_ids(main[k], f"main_carriageway.{k}") for k in keys]
    slip, lane = _ids(site["slip_road"], "slip_road"), _ids(site["merge_lane"], "merge_lane")
    ramp = RampLanelets("entry-1", "entry", slip, lane)
    return SiteLanelets([CarriagewayLanelets("carriageway-0", lanes, [ramp])])


def _ramp(raw: Any, where: str, number: int) -> RampLanelets:
    raw = _mapping(raw, where)
    unknown = set(raw) - {"name", "kind", "slip_road", "lane", "exit_road"}
    if unknown:
        raise PovlInputError(f"site file: unknown key {where}.{sorted(unknown)[0]}")
    kind = raw.get("kind")
    if kind not in RAMP_KINDS:
        raise PovlInputError(f"site file: {where}.kind must be one of {', '.join(RAMP_KINDS)}, got {kind!r}")
    ramp = RampLanelets(
        str(raw.get("name") or f"{kind}-{number}"), kind, _ids(raw.get("slip_road"), f"{where}.slip_road"),
        _ids(raw.get("lane"), f"{where}.lane"), _ids(raw.get("exit_road"), f"{where}.exit_road"),
    )
    needs_slip, needs_exit = kind in ("entry", "weaving"), kind in ("exit", "weaving")
    if needs_slip != bool(ramp.slip_road):
        raise PovlInputError(f"site file: {where}.slip_road must be {'non-empty' if needs_slip else 'empty'} "
                             f"for kind {kind}")
    if needs_exit != bool(ramp.exit_road):
        raise PovlInputError(f"site file: {where}.exit_road must be {'non-empty' if needs_exit else 'empty'} "
                             f"for kind {kind}")
    if kind == "weaving" and not ramp.lane:
        raise PovlInputError(f"site file: {where}.lane must be non-empty for kind weaving")
    return ramp


def site_lanelets_from_description(site: dict[str, Any]) -> SiteLanelets:
    """Lanelet roles from a parsed site file (schema version 2, or version 1 without ``schema_version``).

    Raises:
        PovlInputError: naming the offending key or lanelet.
    """
    site = _mapping(site, "the document")
    version = site.get("schema_version", 1)
    if version == 1:
        parsed = _version_1(site)
    elif version == SCHEMA_VERSION:
        raw_list = site.get("carriageways")
        if not isinstance(raw_list, list) or not raw_list:
            raise PovlInputError("site file: carriageways must be a non-empty list")
        carriageways = []
        for index, raw in enumerate(raw_list):
            where = f"carriageways[{index}]"
            raw = _mapping(raw, where)
            lanes_raw = raw.get("main_lanes")
            if not isinstance(lanes_raw, list) or not lanes_raw:
                raise PovlInputError(f"site file: {where}.main_lanes must be a non-empty list of lanes")
            lanes = [_ids(lane, f"{where}.main_lanes[{k}]") for k, lane in enumerate(lanes_raw)]
            ramps_raw = raw.get("ramps") or []
            if not isinstance(ramps_raw, list):
                raise PovlInputError(f"site file: {where}.ramps must be a list")
            counts: dict[str, int] = {}
            ramps = []
            for k, r in enumerate(ramps_raw):
                kind = r.get("kind") if isinstance(r, dict) else None
                counts[str(kind)] = counts.get(str(kind), 0) + 1
                ramps.append(_ramp(r, f"{where}.ramps[{k}]", counts[str(kind)]))
            carriageways.append(CarriagewayLanelets(str(raw.get("name") or f"carriageway-{index}"), lanes, ramps))
        parsed = SiteLanelets(carriageways)
    else:
        raise PovlInputError(f"site file: unknown schema_version {version!r} (this povl reads 1 and {SCHEMA_VERSION})")
    _check_disjoint(parsed)
    return parsed


def _check_disjoint(site: SiteLanelets) -> None:
    seen: set[int] = set()
    for c in site.carriageways:
        if not any(c.main_lanes):
            raise PovlInputError(f"site file: carriageway {c.name} has no main-lane lanelet")
        for lanelet_id in c.lanelets:
            if lanelet_id in seen:
                raise PovlInputError(f"site file: lanelet {lanelet_id} has two roles")
            seen.add(lanelet_id)


def read_site_file(path: Path, lanelet_map: Any) -> SiteLanelets:
    """Read and check a site file (YAML, ``safe_load``) against ``lanelet_map``; errors name the file."""
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise PovlInputError(f"{path}: not a readable site file ({str(exc).splitlines()[0]})") from None
    try:
        site = site_lanelets_from_description(raw)
        check_lanelets_in_map(site, lanelet_map)
    except PovlInputError as exc:
        raise PovlInputError(f"{path}: {exc}") from None
    return site


def check_lanelets_in_map(site: SiteLanelets, lanelet_map: Any) -> None:
    """Raise :class:`PovlInputError` naming the first lanelet of ``site`` that ``lanelet_map`` lacks,
    or the first pair of a list that is not in driving order.

    Consecutive lanelets of a list must touch (see :func:`continues`); a main lane may instead go
    on further downstream (a lane that drops and comes back).
    """
    known = {ll.id for ll in lanelet_map.laneletLayer}
    for c in site.carriageways:
        for lanelet_id in c.lanelets:
            if lanelet_id not in known:
                raise PovlInputError(f"site file: lanelet {lanelet_id} ({c.name}) is not in the map")
    for c in site.carriageways:
        lists = [(f"{c.name} main lane {k}", lane, True) for k, lane in enumerate(c.main_lanes)]
        lists += [(f"{c.name} {r.name} {role}", getattr(r, role), False)
                  for r in c.ramps for role in ("slip_road", "lane", "exit_road")]
        for where, ids, may_gap in lists:
            for a, b in pairwise(ids):
                if not continues(lanelet_map, a, b) and not (may_gap and _downstream(lanelet_map, a, b)):
                    raise PovlInputError(f"site file: lanelet {b} does not follow lanelet {a} in {where} "
                                         "(lanelet lists are in driving order)")


def continues(lanelet_map: Any, a: int, b: int) -> bool:
    """Whether lanelet ``b`` starts within ``TOUCH_M`` of where lanelet ``a`` ends."""
    end = line_points(lanelet_map.laneletLayer[a].centerline)[-1]
    start = line_points(lanelet_map.laneletLayer[b].centerline)[0]
    return bool(np.hypot(*(start - end)) <= TOUCH_M)


def _downstream(lanelet_map: Any, a: int, b: int) -> bool:
    """Whether lanelet ``b`` starts ahead of where lanelet ``a`` ends, seen along ``a``'s last heading."""
    pts = line_points(lanelet_map.laneletLayer[a].centerline)
    start = line_points(lanelet_map.laneletLayer[b].centerline)[0]
    return float((start - pts[-1]) @ (pts[-1] - pts[-2])) > 0.0
