"""Deriving a site's lanelet roles (carriageways, main lanes, ramps) from its lanelet2 map alone.

How (every step on the map's geometry and lanelet2's routing graph, Germany, vehicles):

1. **Carriageway lanelets.** Every passable lanelet's centre line is sampled every
   ``SAMPLE_SPACING_M``; a lanelet lies *beside* another where a sample of the other, heading the
   same way, is 1-6 m to its side. Geometry rather than the routing graph's ``left``/``right``, so
   that lanelets cut at different places (no shared boundary) are still found side by side. A
   lanelet beside another over at least half its length is a carriageway lanelet; single-lane
   roads (slip roads, off-ramps, connectors) are not.
2. **Carriageways** are the connected groups of carriageway lanelets (joined by ``following`` and
   by lying beside each other); both carriageways of a motorway are two groups, as their lanelets
   head opposite ways. Groups shorter than ``MIN_CARRIAGEWAY_M``, and groups whose longest chain is
   fed by or leads into a single-lane road (a two-lane off-ramp), are not carriageways.
3. **Lanes.** The longest chain of ``following`` lanelets of a group is its spine; every lanelet of
   the group gets a lateral *column* (its median offset from the spine in lane widths). The
   cross-section grows from the spine along ``following`` within a column and to lanelets beside,
   one column over; what it does not reach (a two-lane off-ramp diverging from the carriageway) is
   treated as a ramp road.
4. **Ramps.** The lanelets of one column joined by ``following`` form a run. A run whose
   predecessors are all single-lane roads is fed by an on-ramp; one whose successors all are
   leads into an off-ramp: fed only → ``entry`` (acceleration lane), leading only → ``exit``
   (deceleration lane), both → ``weaving``. Every other run is part of a main lane (a main lane
   that ends without a ramp is a lane drop). The auxiliary lane is where crossing into the main
   lane is allowed: lanelets at its start (end) behind a solid line belong to the slip road
   (off-ramp). A run that goes on to the map's edge is a main lane even where a ramp feeds it (a
   lane gain) or it leads into one (a lane drop into an exit). A main-lane lanelet with a
   single-lane road among its successors (predecessors) is an exit (entry) with no auxiliary lane.
5. **Ramp roads.** The slip road is the chain of single-lane lanelets before the auxiliary lane,
   back to a junction or the map's edge; the off-ramp the chain after it. A chain that links two
   ramps (a connector) is split between them: a lanelet goes to the ramp whose auxiliary lane is
   nearer along the chain, measured to the lanelet's midpoint.

Order and names (so that a derived site compares equal to a written one): lanelet lists in driving
order, main lanes rightmost first, ramps in driving order named ``<kind>-<n>`` per kind, carriageways
by their smallest main-lane lanelet id, named ``carriageway-<i>``.
"""

from __future__ import annotations

from collections import defaultdict
from itertools import pairwise
from typing import Any

import lanelet2
import numpy as np
from scipy.spatial import cKDTree

from povl.errors import PovlInputError
from povl.road.frenet import ReferencePath
from povl.road.polyline import lanelet_width, line_points, polyline_length, resample
from povl.road.site import CarriagewayLanelets, RampLanelets, SiteLanelets

SAMPLE_SPACING_M = 2.0
BESIDE_MIN_M, BESIDE_MAX_M = 1.0, 6.0
BESIDE_SHARE = 0.5
SAME_HEADING_COS = 0.9
MIN_CARRIAGEWAY_M = 100.0
MAP_EDGE_M = 30.0
SIDE_BY_SIDE_M = 10.0  # auxiliary lanes that overlap along the carriageway by more than this lie side by side


def _routing(lanelet_map: Any) -> tuple[Any, Any]:
    rules = lanelet2.traffic_rules.create(
        lanelet2.traffic_rules.Locations.Germany, lanelet2.traffic_rules.Participants.Vehicle
    )
    return rules, lanelet2.routing.RoutingGraph(lanelet_map, rules)


def _crossable(line: Any) -> bool:
    """Whether a boundary line allows a lane change: a dashed line (``dashed``, and in one direction
    ``solid_dashed``/``dashed_solid``), as lanelet2's German rules read it; solid, virtual and road
    border lines do not."""
    subtype = line.attributes["subtype"] if "subtype" in line.attributes else ""
    return "dashed" in subtype


class _MapGeometry:
    """Centre lines, lengths, widths and who lies beside whom, for the passable lanelets of a map."""

    def __init__(self, lanelet_map: Any, rules: Any) -> None:
        self.lanelets = {ll.id: ll for ll in lanelet_map.laneletLayer if rules.canPass(ll)}
        self.ids = sorted(self.lanelets)
        self.centre = {i: line_points(self.lanelets[i].centerline) for i in self.ids}
        self.length = {i: polyline_length(self.centre[i]) for i in self.ids}
        self.width = {i: lanelet_width(self.lanelets[i]) for i in self.ids}
        if not self.ids:
            self.beside_share, self.open_share, self.beside_pairs = {}, {}, set()
            return
        self.beside_share, self.open_share, self.beside_pairs = self._beside()

    def _beside(self) -> tuple[dict[int, float], dict[int, float], set[tuple[int, int]]]:
        """Per lanelet, the share of its length beside another lanelet (across any line, and across a
        line that allows a lane change), and the pairs of lanelets found beside each other."""
        samples = [resample(self.centre[i], SAMPLE_SPACING_M) for i in self.ids]
        owner = np.concatenate([np.full(len(p), k) for k, p in enumerate(samples)])
        pts = np.concatenate(samples)
        tangent = np.concatenate([np.gradient(p, axis=0) for p in samples])
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
        left_open = np.array([_crossable(self.lanelets[i].leftBound) for i in self.ids])
        right_open = np.array([_crossable(self.lanelets[i].rightBound) for i in self.ids])
        pairs = cKDTree(pts).query_pairs(BESIDE_MAX_M, output_type="ndarray")
        i, j = pairs[:, 0], pairs[:, 1]
        rel = pts[j] - pts[i]
        along = np.einsum("ij,ij->i", rel, tangent[i])
        cross = tangent[i, 0] * rel[:, 1] - tangent[i, 1] * rel[:, 0]  # > 0: j lies left of i
        ok = (
            (owner[i] != owner[j])
            & (np.einsum("ij,ij->i", tangent[i], tangent[j]) > SAME_HEADING_COS)
            & (np.abs(along) <= SAMPLE_SPACING_M)
            & (np.abs(cross) >= BESIDE_MIN_M)
            & (np.abs(cross) <= BESIDE_MAX_M)
        )
        i, j, left = i[ok], j[ok], cross[ok] > 0
        beside = np.zeros(len(pts), dtype=bool)
        beside[i] = beside[j] = True
        crossing = np.zeros(len(pts), dtype=bool)
        crossing[i[np.where(left, left_open[owner[i]], right_open[owner[i]])]] = True
        crossing[j[np.where(left, right_open[owner[j]], left_open[owner[j]])]] = True
        count = np.bincount(owner, minlength=len(self.ids))
        share_any = np.bincount(owner, weights=beside, minlength=len(self.ids)) / count
        share_open = np.bincount(owner, weights=crossing, minlength=len(self.ids)) / count
        ids = np.asarray(self.ids)
        pairs = np.unique(np.sort(np.stack([ids[owner[i]], ids[owner[j]]], axis=1), axis=1), axis=0)
        beside_pairs = {(int(a), int(b)) for a, b in pairs}
        return (dict(zip(self.ids, share_any.tolist(), strict=True)),
                dict(zip(self.ids, share_open.tolist(), strict=True)), beside_pairs)


def _components(nodes: set[int], edges: list[tuple[int, int]]) -> list[set[int]]:
    parent = {n: n for n in nodes}

    def find(n: int) -> int:
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for a, b in edges:
        if a in parent and b in parent:
            parent[find(a)] = find(b)
    groups: dict[int, set[int]] = defaultdict(set)
    for n in nodes:
        groups[find(n)].add(n)
    return list(groups.values())


class _Deriver:
    def __init__(self, lanelet_map: Any, source: str) -> None:
        rules, self.graph = _routing(lanelet_map)
        self.geo = _MapGeometry(lanelet_map, rules)
        if not self.geo.ids:
            self.succ, self.pred, self.carriageway = {}, {}, set()
            return
        self.source = source
        ll = self.geo.lanelets
        self.succ = {i: [f.id for f in self.graph.following(ll[i]) if f.id in ll] for i in self.geo.ids}
        self.pred = {i: [p.id for p in self.graph.previous(ll[i]) if p.id in ll] for i in self.geo.ids}
        self.carriageway = self._carriageway_lanelets()

    def _carriageway_lanelets(self) -> set[int]:
        """Lanelets beside another across a lane-change line, plus stretches beside others behind solid
        lines that lie between such lanelets (or the map's edge) at both ends."""
        geo = self.geo
        strict = {i for i in geo.ids if geo.open_share[i] >= BESIDE_SHARE}
        weak = {i for i in geo.ids if geo.beside_share[i] >= BESIDE_SHARE and i not in strict}
        out = set(strict)
        for chain in _components(weak, [(a, b) for a in weak for b in self.succ[a] if b in weak]):
            before = {p for i in chain for p in self.pred[i]} - chain
            after = {n for i in chain for n in self.succ[i]} - chain
            if (before or after) and before <= strict and after <= strict:
                out |= chain
        return out

    def fail(self, reason: str) -> PovlInputError:
        return PovlInputError(
            f"cannot derive the road model from the map: {reason}; run `povl sites {self.source} --write SITE.yaml`, "
            "check it and save it beside the map as maps/sites/<map name>.yaml"
        )

    def derive(self) -> SiteLanelets:
        if not self.geo.ids:
            raise self.fail("no lanelet a vehicle may drive on")
        edges = [(a, b) for a in self.carriageway for b in self.succ[a] if b in self.carriageway]
        edges += [(a, b) for a, b in self.geo.beside_pairs if a in self.carriageway and b in self.carriageway]
        groups = [g for g in _components(self.carriageway, edges) if self._is_carriageway(g)]
        self.carriageway = set().union(*groups)
        if not groups:
            raise self.fail("no multi-lane carriageway found")
        layouts = [self._layout(g) for g in groups]
        for group, (kept, _, _) in zip(groups, layouts, strict=True):
            self.carriageway -= group - kept  # lanelets off the carriageway's cross-section are ramp roads
        derived = [self._carriageway(*layout) for layout in layouts]
        derived.sort(key=lambda c: min(i for lane in c[0] for i in lane))
        claims = self._split_shared_roads([ramps for _, ramps in derived])
        out = []
        for index, ((lanes, _), ramps) in enumerate(zip(derived, claims, strict=True)):
            out.append(CarriagewayLanelets(f"carriageway-{index}", lanes, _named(ramps)))
        return SiteLanelets(out)

    def _is_carriageway(self, group: set[int]) -> bool:
        """Long enough, and its spine is not fed by or leading into a single-lane road (a multi-lane
        road reached from a ramp, such as a two-lane off-ramp, is a ramp road)."""
        spine, length = self._longest_chain(group)
        fed = any(p not in self.carriageway for p in self.pred[spine[0]])
        leads = any(n not in self.carriageway for n in self.succ[spine[-1]])
        return length >= MIN_CARRIAGEWAY_M and not fed and not leads

    def _longest_chain(self, group: set[int]) -> tuple[list[int], float]:
        """The longest ``following`` chain inside ``group`` and its length [m]."""
        indegree = {i: sum(p in group for p in self.pred[i]) for i in group}
        order, ready = [], sorted(i for i, d in indegree.items() if d == 0)
        while ready:
            node = ready.pop()
            order.append(node)
            for nxt in self.succ[node]:
                if nxt in group:
                    indegree[nxt] -= 1
                    if indegree[nxt] == 0:
                        ready.append(nxt)
        if len(order) != len(group):
            raise self.fail("its lanelets form a loop")
        best: dict[int, tuple[float, int | None]] = {}
        for node in reversed(order):
            tail = max(((best[n][0], n) for n in self.succ[node] if n in group), default=(0.0, None))
            best[node] = (self.geo.length[node] + tail[0], tail[1])
        start = max(order, key=lambda n: (best[n][0], -n))
        chain, node = [], start
        while node is not None:
            chain.append(node)
            node = best[node][1]
        return chain, best[start][0]

    def _layout(self, group: set[int]) -> tuple[set[int], dict[int, int], dict[int, tuple[float, float]]]:
        """The lanelets of a group's cross-section, each one's lateral column and ``(s_start, s_end)`` [m].

        The cross-section grows from the spine lane by lane: along ``following`` within a column and
        to a lanelet beside, one column over. A multi-lane road that diverges from the carriageway
        (a two-lane off-ramp) is reached by neither and is left out.
        """
        spine, _ = self._longest_chain(group)
        frame = ReferencePath(np.concatenate([self.geo.centre[i] if k == 0 else self.geo.centre[i][1:]
                                              for k, i in enumerate(spine)]))
        width = float(np.median([self.geo.width[i] for i in group]))
        extent, column = {}, {}
        for i in group:
            s, d = frame.to_frenet(self.geo.centre[i][:, 0], self.geo.centre[i][:, 1])
            extent[i] = (float(s[0]), float(s[-1]))
            column[i] = int(np.rint(np.median(d) / width))
        beside: dict[int, set[int]] = defaultdict(set)
        for a, b in self.geo.beside_pairs:
            if a in group and b in group and abs(column[a] - column[b]) == 1:
                beside[a].add(b)
                beside[b].add(a)
        kept, frontier = set(spine), list(spine)
        while frontier:
            node = frontier.pop()
            near = {n for n in [*self.succ[node], *self.pred[node]] if n in group and column[n] == column[node]}
            for n in (near | beside[node]) - kept:
                kept.add(n)
                frontier.append(n)
        return kept, column, extent

    def _carriageway(self, group: set[int], column: dict[int, int], extent: dict[int, tuple[float, float]]
                     ) -> tuple[list[list[int]], list[tuple[float, RampLanelets]]]:
        start_s = {i: extent[i][0] for i in group}
        s_lo = min(v[0] for v in extent.values() if v)
        s_hi = max(v[1] for v in extent.values() if v)
        runs = _components(group, [(a, b) for a in group for b in self.succ[a] if b in group
                                   and column[a] == column[b]])
        main_runs: dict[int, list[int]] = defaultdict(list)
        ramps: list[tuple[float, RampLanelets]] = []
        ramp_columns: list[tuple[int, int]] = []
        for run in runs:
            ordered = sorted(run, key=lambda i: start_s[i])
            head, tail = ordered[0], ordered[-1]
            before = [p for p in self.pred[head] if p not in run]
            after = [n for n in self.succ[tail] if n not in run]
            fed = bool(before) and all(p not in self.carriageway for p in before)
            leads = bool(after) and all(n not in self.carriageway for n in after)
            # a lane that runs on to the map's edge is a main lane (a lane gain or drop at a ramp),
            # the ramp joining or leaving it directly
            fed &= extent[tail][1] < s_hi - MAP_EDGE_M or leads
            leads &= extent[head][0] > s_lo + MAP_EDGE_M or fed
            if not fed and not leads:
                main_runs[column[head]].extend(ordered)
                continue
            ramp_columns.append((column[head], head))
            ramps.append((start_s[head], self._ramp(ordered, fed, leads)))
        if not main_runs:
            raise self.fail("a carriageway has no main lane")
        for ramp_column, head in ramp_columns:
            if ramp_column > min(main_runs):
                raise self.fail(f"a ramp joins or leaves on the left of the carriageway (lanelet {head}), "
                                "which the road model does not hold")
        lanes = [sorted(main_runs[c], key=lambda i: start_s[i]) for c in sorted(main_runs)]
        for lane in lanes:  # ramps that join or leave a main lane with no auxiliary lane
            for i in lane:
                for n in self.succ[i]:
                    if n not in self.carriageway:
                        ramps.append((start_s[i], RampLanelets("", "exit", [], [], self._chain(n, forward=True))))
                for p in self.pred[i]:
                    if p not in self.carriageway:
                        ramps.append((start_s[i], RampLanelets("", "entry", self._chain(p, forward=False), [], [])))
        lane_ramps = sorted((r for _, r in ramps if r.lane), key=lambda r: start_s[r.lane[0]])
        for a, b in pairwise(lane_ramps):
            if start_s[b.lane[0]] < extent[a.lane[-1]][1] - SIDE_BY_SIDE_M:
                raise self.fail(f"auxiliary lanes {a.lane[0]} and {b.lane[0]} lie side by side")
        ramps.sort(key=lambda item: item[0])
        return lanes, ramps

    def _ramp(self, lane: list[int], fed: bool, leads: bool) -> RampLanelets:
        lane = list(lane)
        slip_extra: list[int] = []
        exit_extra: list[int] = []
        ll = self.geo.lanelets
        while fed and len(lane) > 1 and not _crossable(ll[lane[0]].leftBound):
            slip_extra.append(lane.pop(0))
        while leads and len(lane) > 1 and not _crossable(ll[lane[-1]].leftBound):
            exit_extra.insert(0, lane.pop())
        head = slip_extra[0] if slip_extra else lane[0]
        tail = exit_extra[-1] if exit_extra else lane[-1]
        slip = [*self._chain(self._single(self.pred[head], head), forward=False), *slip_extra] if fed else []
        exit_road = [*exit_extra, *self._chain(self._single(self.succ[tail], tail), forward=True)] if leads else []
        kind = "weaving" if fed and leads else "entry" if fed else "exit"
        return RampLanelets("", kind, slip, lane, exit_road)

    def _single(self, candidates: list[int], at: int) -> int:
        roads = sorted(c for c in candidates if c not in self.carriageway)
        if len(roads) != 1:
            raise self.fail(f"lanelet {at} meets {len(roads)} single-lane roads")
        return roads[0]

    def _chain(self, start: int, forward: bool) -> list[int]:
        """Single-lane lanelets from ``start`` onwards (or backwards) while the road neither splits nor joins."""
        step, back = (self.succ, self.pred) if forward else (self.pred, self.succ)
        chain = [start]
        while True:
            nxt = step[chain[-1]]
            if len(nxt) != 1 or nxt[0] in self.carriageway or nxt[0] in chain or len(back[nxt[0]]) != 1:
                break
            chain.append(nxt[0])
        return chain if forward else chain[::-1]

    def _split_shared_roads(self, per_carriageway: list[list[tuple[float, RampLanelets]]]) -> list[list[RampLanelets]]:
        """Give each single-lane lanelet claimed by two ramps (a connector) to the nearer one."""
        distance: dict[int, list[tuple[float, int, int]]] = defaultdict(list)
        for c, ramps in enumerate(per_carriageway):
            for k, (_, ramp) in enumerate(ramps):
                for road in (ramp.slip_road[::-1], ramp.exit_road):
                    travelled = 0.0
                    for lanelet_id in road:
                        distance[lanelet_id].append((travelled + 0.5 * self.geo.length[lanelet_id], c, k))
                        travelled += self.geo.length[lanelet_id]
        owner = {i: min(claims)[1:] for i, claims in distance.items()}
        out = []
        for c, ramps in enumerate(per_carriageway):
            kept = []
            for k, (_, ramp) in enumerate(ramps):
                slip = [i for i in ramp.slip_road if owner[i] == (c, k)]
                exit_road = [i for i in ramp.exit_road if owner[i] == (c, k)]
                kept.append(RampLanelets("", ramp.kind, slip, ramp.lane, exit_road))
            out.append(kept)
        return out


def _named(ramps: list[RampLanelets]) -> list[RampLanelets]:
    counts: dict[str, int] = defaultdict(int)
    out = []
    for ramp in ramps:
        counts[ramp.kind] += 1
        out.append(RampLanelets(f"{ramp.kind}-{counts[ramp.kind]}", ramp.kind, ramp.slip_road, ramp.lane,
                                ramp.exit_road))
    return out


def derive_site_lanelets(lanelet_map: Any, source: str = "MAP.osm") -> SiteLanelets:
    """The lanelet roles of every carriageway of ``lanelet_map``, derived from the map alone.

    Args:
        lanelet_map: a lanelet2 ``LaneletMap`` in a metric frame.
        source: the map's file name, for the error message.

    Raises:
        PovlInputError: where the map is ambiguous; the message says which ``povl sites`` command
            writes a site file to check and edit.
    """
    return _Deriver(lanelet_map, source).derive()

