"""The SUMO network of an interchange site (weaving section or exit), built with netconvert.

Edges: ``main_in`` (upstream, ``n`` lanes), ``main_aux`` (``n + 1`` lanes, lane 0 the auxiliary
lane), ``main_out`` (``n`` lanes), the single-lane off-ramp ``exit`` and, at a weaving site, the
single-lane slip road ``ramp``. The auxiliary lane's only successor is the off-ramp and the main
lanes lead on to main lanes, so SUMO makes every vehicle whose route changes between the
carriageway and a ramp change lanes inside ``main_aux``. At an exit site nothing leads into the
deceleration lane: it is entered by a lane change only.

A weaving section deadlocks in SUMO when a merging vehicle waits at the end of the auxiliary lane
beside a diverging one waiting at the end of the rightmost main lane (each needs the other's
place, and with teleporting off the queue never clears). As SUMO's documentation recommends for
combined on-off-ramps, the rightmost main lane there also connects to the off-ramp: a diverging
vehicle that could not change lanes in time still takes its exit, across the tip of the gore (in
the default traffic one or two vehicles per six minutes, all others change lanes on the way).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from povl.sim.network import (
    MAIN_AUX_EDGE,
    RAMP_EDGE,
    SiteNetwork,
    connection_element,
    main_connections,
    main_edge_element,
    ramp_edge_element,
    read_network,
    run_netconvert,
    shape_attribute,
    write_elements,
    write_node_file,
)
from povl.sim.sites import InterchangeSite

EXIT_EDGE = "exit"
GORE_JUNCTION_M = 20.0
AUX_LANE = f"{MAIN_AUX_EDGE}_0"


def _gore_junction(site: InterchangeSite) -> str:
    """The ``shape`` attribute of the junction where a weaving lane leaves as the off-ramp.

    The junction spans ``GORE_JUNCTION_M`` along the carriageway, so the internal lane from the
    rightmost main lane to the off-ramp is a lane change of that length, and its length differs
    little from the straight one's beside it (SUMO gives both lanes of an internal edge one length).
    """
    main = site.main_path()
    s = np.linspace(site.aux_length - GORE_JUNCTION_M / 2.0, site.aux_length + GORE_JUNCTION_M / 2.0, 11)
    right = site.aux_lane_d - site.lane_width / 2.0 - 0.5
    x_left, y_left = main.to_cartesian(s, 0.5)
    x_right, y_right = main.to_cartesian(s[::-1], right)
    return f' shape="{shape_attribute(np.concatenate([x_left, x_right]), np.concatenate([y_left, y_right]))}"'


def write_interchange_network(site: InterchangeSite, workdir: Path) -> Path:
    """Write node/edge/connection files for ``site`` and run netconvert; return the net file."""
    main = site.main_path()
    s_nodes = {
        "A": -site.upstream,
        "B": 0.0,
        "C": site.aux_length,
        "D": site.aux_length + site.downstream,
    }
    node_xy = {name: main.to_cartesian(s, 0.0) for name, s in s_nodes.items()}
    exit_x, exit_y = main.to_cartesian(*site.exit_centre_frenet())
    node_xy["X"] = (exit_x[-1], exit_y[-1])
    if site.has_slip_road:
        ramp_x, ramp_y = main.to_cartesian(*site.ramp_centre_frenet())
        node_xy["R"] = (ramp_x[0], ramp_y[0])
    shapes = {"C": _gore_junction(site)} if site.has_slip_road else {}
    write_node_file(workdir, node_xy, shapes)

    def main_edge(edge_id: str, start: str, end: str, lanes: int) -> str:
        return main_edge_element(main, s_nodes, site.speed_limit, site.lane_width, edge_id, (start, end), lanes)

    n = site.n_main_lanes
    edges = [
        main_edge("main_in", "A", "B", n),
        main_edge(MAIN_AUX_EDGE, "B", "C", n + 1),
        main_edge("main_out", "C", "D", n),
        ramp_edge_element(EXIT_EDGE, ("C", "X"), site.exit_speed, site.lane_width, exit_x, exit_y),
    ]
    connections = [connection_element(MAIN_AUX_EDGE, EXIT_EDGE, 0, 0)]
    if site.has_slip_road:
        edges.append(ramp_edge_element(RAMP_EDGE, ("R", "B"), site.ramp_speed, site.lane_width, ramp_x, ramp_y))
        connections.append(connection_element(RAMP_EDGE, MAIN_AUX_EDGE, 0, 0))
        # SUMO's pattern against weaving deadlocks: the rightmost main lane also reaches the off-ramp
        connections.append(connection_element(MAIN_AUX_EDGE, EXIT_EDGE, 1, 0))
    write_elements(workdir / "site.edg.xml", "edges", edges)
    write_elements(workdir / "site.con.xml", "connections", [*connections, *main_connections(MAIN_AUX_EDGE, n)])
    return run_netconvert(workdir)


def read_interchange_network(net_file: Path, site: InterchangeSite) -> SiteNetwork:
    """Read the network of ``site``: main lanes, the slip road (weaving) and the auxiliary lane into the off-ramp."""
    ramp_lane = f"{RAMP_EDGE}_0" if site.has_slip_road else None
    return read_network(net_file, site.main_path(), ramp_lane=ramp_lane, aux_lane=AUX_LANE)
