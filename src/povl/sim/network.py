"""The SUMO network of a merge site, built with netconvert, and its lanes in the main Frenet frame.

Edges: ``main_in`` (upstream, ``n`` lanes), ``main_acc`` (``n + 1`` lanes, lane 0 is the
acceleration lane), ``main_out`` (``n`` lanes) and the single-lane ``ramp``. The acceleration lane
has no successor, so SUMO makes every merging vehicle change lanes before its end. A drawn site
with a downstream bottleneck (:class:`povl.sim.sites.Bottleneck`) ends in a further edge
``main_neck`` (``m <= n`` lanes at a lower speed limit) into which only the ``m`` leftmost lanes of
``main_out`` lead, so the vehicles on its other lanes change lanes to the left before it. The networks
of interchange sites are written by :mod:`povl.sim.network_interchange`; :func:`read_network`
reads both.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sumolib

from povl.road import ReferencePath
from povl.sim.sites import DrawnSite, Site
from povl.sim.sumo_tools import run_sumo_tool

MAIN_EDGES = ("main_in", "main_acc", "main_out")
MAIN_AUX_EDGE = "main_aux"  # an interchange site's section with the auxiliary lane
RAMP_EDGE = "ramp"
NECK_EDGE = "main_neck"  # a drawn site's downstream bottleneck


def main_route_edges(site: Site) -> tuple[str, ...]:
    """The main carriageway's edges of an entry site, upstream first (with ``main_neck`` where it has a bottleneck)."""
    if isinstance(site, DrawnSite) and site.bottleneck is not None:
        return (*MAIN_EDGES, NECK_EDGE)
    return MAIN_EDGES


def shape_attribute(points_x: np.ndarray, points_y: np.ndarray) -> str:
    """A SUMO ``shape`` attribute: ``x,y`` pairs [m] with four decimals."""
    return " ".join(f"{x:.4f},{y:.4f}" for x, y in zip(points_x, points_y, strict=True))


def main_edge_element(main: ReferencePath, s_nodes: dict[str, float], speed: float, lane_width: float,
                      edge_id: str, ends: tuple[str, str], lanes: int) -> str:
    """The ``<edge>`` of a main-carriageway section between nodes ``ends``, along the main path.

    Args:
        main: the main path (the carriageway's left edge); s_nodes: node name -> its ``s`` [m].
        speed: speed limit [m/s]; lane_width: [m]; lanes: number of lanes.
    """
    start, end = ends
    s = main.s_vertices
    inner = s[(s > s_nodes[start]) & (s < s_nodes[end])]
    x, y = main.to_cartesian(np.concatenate([[s_nodes[start]], inner, [s_nodes[end]]]), 0.0)
    return (
        f'  <edge id="{edge_id}" from="{start}" to="{end}" numLanes="{lanes}" '
        f'speed="{speed:.3f}" width="{lane_width}" spreadType="right" '
        f'shape="{shape_attribute(x, y)}"/>'
    )


def ramp_edge_element(edge_id: str, ends: tuple[str, str], speed: float, lane_width: float,
                      x: np.ndarray, y: np.ndarray) -> str:
    """The single-lane ``<edge>`` of a slip road or off-ramp between nodes ``ends``, along ``x``, ``y`` [m].

    Args:
        speed: speed limit [m/s]; lane_width: [m]; x, y: the ramp's centre line [m].
    """
    start, end = ends
    return (
        f'  <edge id="{edge_id}" from="{start}" to="{end}" numLanes="1" speed="{speed:.3f}" '
        f'width="{lane_width}" spreadType="center" shape="{shape_attribute(x, y)}"/>'
    )


def connection_element(from_edge: str, to_edge: str, from_lane: int, to_lane: int) -> str:
    """A ``<connection>`` from lane ``from_lane`` of ``from_edge`` to lane ``to_lane`` of ``to_edge``."""
    return f'  <connection from="{from_edge}" to="{to_edge}" fromLane="{from_lane}" toLane="{to_lane}"/>'


def main_connections(section_edge: str, n_lanes: int) -> list[str]:
    """The connections of ``n_lanes`` main lanes into and out of ``section_edge`` (whose lane 0 is the extra lane)."""
    connections = []
    for lane in range(n_lanes):
        connections.append(connection_element("main_in", section_edge, lane, lane + 1))
        connections.append(connection_element(section_edge, "main_out", lane + 1, lane))
    return connections


def write_elements(path: Path, root: str, elements: list[str]) -> None:
    """Write ``elements`` (one line each) inside a ``<root>`` element to ``path``."""
    path.write_text(f"<{root}>\n" + "\n".join(elements) + f"\n</{root}>\n")


def write_node_file(
    workdir: Path, node_xy: dict[str, tuple[float, float]], shapes: dict[str, str] | None = None
) -> None:
    """Write ``site.nod.xml``: node name -> ``(x, y)`` [m], with extra attributes per node from ``shapes``."""
    shapes = shapes or {}
    write_elements(workdir / "site.nod.xml", "nodes", [
        f'  <node id="{name}" x="{float(x):.4f}" y="{float(y):.4f}"{shapes.get(name, "")}/>'
        for name, (x, y) in node_xy.items()
    ])


def write_network(site: Site, workdir: Path) -> Path:
    """Write node/edge/connection files for ``site`` and run netconvert; return the net file."""
    main = site.main_path()
    s_nodes = {
        "A": -site.upstream,
        "B": 0.0,
        "C": site.acceleration_length,
        "D": site.acceleration_length + site.downstream,
    }
    neck = site.bottleneck if isinstance(site, DrawnSite) else None
    if neck is not None:
        s_nodes = {**s_nodes, "E": neck.start}
    ramp_s, ramp_d = site.ramp_centre_frenet()
    ramp_x, ramp_y = main.to_cartesian(ramp_s, ramp_d)
    node_xy = {name: main.to_cartesian(s, 0.0) for name, s in s_nodes.items()}
    node_xy["R"] = (ramp_x[0], ramp_y[0])
    write_node_file(workdir, node_xy)

    def main_edge(edge_id: str, start: str, end: str, lanes: int) -> str:
        return main_edge_element(main, s_nodes, site.speed_limit, site.lane_width, edge_id, (start, end), lanes)

    n = site.n_main_lanes
    edges = [
        main_edge("main_in", "A", "B", n),
        main_edge("main_acc", "B", "C", n + 1),
        main_edge("main_out", "C", "E" if neck is not None else "D", n),
        ramp_edge_element(RAMP_EDGE, ("R", "B"), site.ramp_speed, site.lane_width, ramp_x, ramp_y),
    ]
    connections = [connection_element(RAMP_EDGE, "main_acc", 0, 0), *main_connections("main_acc", n)]
    if neck is not None:
        edges.append(main_edge_element(main, s_nodes, neck.speed, site.lane_width, NECK_EDGE, ("E", "D"), neck.lanes))
        connections += bottleneck_connections(n, neck.lanes)
    write_elements(workdir / "site.edg.xml", "edges", edges)
    write_elements(workdir / "site.con.xml", "connections", connections)
    return run_netconvert(workdir)


def bottleneck_connections(n_lanes: int, neck_lanes: int) -> list[str]:
    """Connections of ``main_out`` into ``main_neck``: the ``neck_lanes`` leftmost lanes go straight on.

    Both edges hang to the right of the carriageway's left edge, so lane ``k`` of ``main_out``
    continues as lane ``k - (n_lanes - neck_lanes)`` of the bottleneck; the rightmost lanes end.
    """
    dropped = n_lanes - neck_lanes
    return [connection_element("main_out", NECK_EDGE, k, k - dropped) for k in range(dropped, n_lanes)]


def run_netconvert(workdir: Path) -> Path:
    """Run netconvert on ``site.nod.xml``, ``site.edg.xml`` and ``site.con.xml`` in ``workdir``; return the net."""
    net = workdir / "site.net.xml"
    run_sumo_tool(
        "netconvert",
        [
            "--node-files", "site.nod.xml", "--edge-files", "site.edg.xml",
            "--connection-files", "site.con.xml", "--output-file", net.name,
            "--offset.disable-normalization", "true", "--no-turnarounds", "true",
            "--geometry.remove", "false", "--precision", "4", "--no-warnings", "true",
        ],
        cwd=workdir,
    )
    return net


@dataclass(frozen=True)
class LaneGeometry:
    """One SUMO lane (normal or junction-internal) expressed in the main carriageway's Frenet frame.

    Attributes:
        lane_id: SUMO lane id.
        sumo_length: SUMO's length [m] of the lane (the range of ``pos``; equal for all lanes of a
            curved edge, so it is not the lane's true length there).
        arc: ``(K,)`` true arc length [m] of the lane shape at its vertices.
        s: ``(K,)`` main-frame ``s`` [m] of the vertices.
        d: ``(K,)`` main-frame ``d`` [m] of the vertices.
        x: ``(K,)`` vertex ``x`` [m].
        y: ``(K,)`` vertex ``y`` [m].
        width: lane width [m].
    """

    lane_id: str
    sumo_length: float
    arc: np.ndarray
    s: np.ndarray
    d: np.ndarray
    x: np.ndarray
    y: np.ndarray
    width: float

    def frenet(self, pos: np.ndarray, pos_lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Main-frame ``(s, d)`` [m] of vehicles at SUMO ``pos`` [m] and ``posLat`` [m] on this lane."""
        arc = np.clip(pos, 0.0, self.sumo_length) * (self.arc[-1] / self.sumo_length)
        return np.interp(arc, self.arc, self.s), np.interp(arc, self.arc, self.d) + pos_lat


@dataclass(frozen=True)
class SiteNetwork:
    """The netconvert output of a site: its file, every lane's geometry and the lane sequences.

    Attributes:
        net_file: the ``.net.xml``.
        lanes: every lane, junction-internal ones included, by SUMO lane id.
        main_tracks: per main lane (0 = rightmost), its lane ids from upstream to downstream.
        ramp_track: the slip road's lane ids and the lanes they lead into (empty without a slip road).
        aux_track: where the auxiliary lane continues into an off-ramp: the auxiliary lane and the
            off-ramp's lane ids (empty otherwise).
    """

    net_file: Path
    lanes: dict[str, LaneGeometry]
    main_tracks: list[list[str]]
    ramp_track: list[str]
    aux_track: list[str] = field(default_factory=list)


def read_network(
    net_file: Path, main: ReferencePath, ramp_lane: str | None = f"{RAMP_EDGE}_0", aux_lane: str | None = None
) -> SiteNetwork:
    """Read lanes (with junction-internal ones) of a netconvert output into the main frame.

    Args:
        net_file: the netconvert output; its main carriageway enters on edge ``main_in``.
        main: the main carriageway's reference path.
        ramp_lane: the slip road's lane, followed downstream into ``ramp_track`` (``None``: no slip road).
        aux_lane: the auxiliary lane that continues into an off-ramp, followed into ``aux_track``.
    """
    net = sumolib.net.readNet(str(net_file), withInternal=True)
    lanes: dict[str, LaneGeometry] = {}
    for edge in net.getEdges(withInternal=True):
        for lane in edge.getLanes():
            xy = np.asarray(lane.getShape(), dtype=np.float64)
            arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
            s, d = main.to_frenet(xy[:, 0], xy[:, 1])
            lanes[lane.getID()] = LaneGeometry(
                lane.getID(), float(lane.getLength()), arc, s, d, xy[:, 0], xy[:, 1], float(lane.getWidth())
            )

    def on_main(lane: sumolib.net.lane.Lane) -> bool:
        return lane.getEdge().getID() in (*MAIN_EDGES, MAIN_AUX_EDGE, NECK_EDGE)

    def follow(lane_id: str) -> list[str]:
        """The lanes from ``lane_id`` downstream; a main lane goes on along main lanes where it can."""
        sequence = [lane_id]
        lane = net.getLane(lane_id)
        while outgoing := lane.getOutgoing():
            conn = min(outgoing, key=lambda c, lane=lane: on_main(lane) and not on_main(c.getToLane()))
            via = conn.getViaLaneID()
            if via:
                sequence.append(via)
            lane = conn.getToLane()
            sequence.append(lane.getID())
        return sequence

    n_main = len(net.getEdge("main_in").getLanes())
    main_tracks = [follow(f"main_in_{k}") for k in range(n_main)]
    ramp_track = follow(ramp_lane) if ramp_lane else []
    return SiteNetwork(net_file, lanes, main_tracks, ramp_track, follow(aux_lane) if aux_lane else [])
