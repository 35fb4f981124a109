"""Traffic demand and driver population of a simulated recording, written as a SUMO route file."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from povl.sim.network import MAIN_AUX_EDGE, MAIN_EDGES, RAMP_EDGE
from povl.sim.network_interchange import EXIT_EDGE
from povl.sim.sites import InterchangeSite, Site

FRAME_RATE = 25
STEP_LENGTH_S = 1.0 / FRAME_RATE
WARMUP_S = 90.0

# (SUMO vClass, levelX class, length [m], width [m], share within its group)
CAR_TYPES = (
    ("passenger", "car", 4.3, 1.80, 0.35),
    ("passenger", "car", 4.7, 1.85, 0.35),
    ("passenger", "car", 5.0, 1.95, 0.20),
    ("delivery", "van", 5.6, 2.05, 0.10),
)
TRUCK_TYPES = (
    ("truck", "truck", 10.5, 2.50, 0.30),
    ("truck", "truck", 16.5, 2.55, 0.70),
)
# (sigma: driver imperfection, share): a spread of careful and sloppy drivers
SIGMAS = ((0.2, 0.4), (0.45, 0.4), (0.7, 0.2))
# vehicles heading for an off-ramp arrive more often in the right lanes: lane k (0 = rightmost)
# carries a share proportional to EXIT_LANE_DECAY**k of them
EXIT_LANE_DECAY = 0.3


@dataclass(frozen=True)
class TrafficSpec:
    """Demand of one recording.

    Attributes:
        main_flow: vehicles per hour and lane arriving on the main carriageway.
        ramp_flow: vehicles per hour arriving on the slip road; at an ``exit`` site, vehicles per
            hour of the main carriageway's arrivals that take the off-ramp.
        truck_share: fraction of trucks (cars and vans otherwise).
        speed_spread: standard deviation of the drivers' desired-speed factor.
    """

    main_flow: float
    ramp_flow: float
    truck_share: float = 0.12
    speed_spread: float = 0.10

    def to_json(self) -> dict[str, float]:
        """Plain-JSON form."""
        return asdict(self)


def vehicle_classes() -> dict[str, tuple[str, float, float]]:
    """SUMO vType id -> (levelX class, length [m], width [m]) for every type the routes use."""
    out: dict[str, tuple[str, float, float]] = {}
    for group, types in (("car", CAR_TYPES), ("truck", TRUCK_TYPES)):
        for i, (_, cls, length, width, _) in enumerate(types):
            for j, _ in enumerate(SIGMAS):
                out[f"{group}{i}_s{j}"] = (cls, length, width)
    return out


def _vtypes(traffic: TrafficSpec, lc_strategic: float | None = None) -> list[str]:
    """The ``vType`` lines of the driver population; ``lc_strategic`` sets SUMO's ``lcStrategic`` (default 1)."""
    strategic = "" if lc_strategic is None else f' lcStrategic="{lc_strategic:g}"'
    lines = []
    spread = traffic.speed_spread
    for group, types, share in (
        ("car", CAR_TYPES, 1.0 - traffic.truck_share),
        ("truck", TRUCK_TYPES, traffic.truck_share),
    ):
        for i, (vclass, _, length, width, p_type) in enumerate(types):
            for j, (sigma, p_sigma) in enumerate(SIGMAS):
                truck = group == "truck"
                params = (
                    f'accel="{1.1 if truck else 2.6}" decel="{3.5 if truck else 4.5}" '
                    f'emergencyDecel="{7.0 if truck else 9.0}" '
                    f'maxSpeed="{25.0 if truck else 55.0}" tau="{1.3 if truck else 1.0}" '
                    f'minGap="{3.0 if truck else 2.5}" '
                    f'speedFactor="normc(1.0,{spread * (0.4 if truck else 1.0):.3f},0.7,1.3)" '
                    f'maxSpeedLat="{0.8 if truck else 1.0}" lcSpeedGain="{0.6 if truck else 1.0}" '
                    f'lcKeepRight="{2.0 if truck else 1.0}" lcCooperative="0.9" lcAssertive="1.3" '
                    f'lcSublane="0.6"{strategic} latAlignment="center"'
                )
                lines.append(
                    f'    <vType id="{group}{i}_s{j}" vClass="{vclass}" length="{length}" width="{width}" '
                    f'sigma="{sigma}" sigmaStep="1.0" carFollowModel="Krauss" laneChangeModel="SL2015" '
                    f'probability="{share * p_type * p_sigma:.6f}" {params}/>'
                )
    return lines


def write_routes(site: Site, traffic: TrafficSpec, duration_s: float, workdir: Path) -> Path:
    """Write the route file: random arrivals on every main lane and on the slip road."""
    end = WARMUP_S + duration_s
    flows = []
    for lane in range(site.n_main_lanes):
        flows += _flow(f"main{lane}", "through", end, traffic.main_flow, lane, skip_empty=False)
    flows += _flow("ramp", "merge", end, traffic.ramp_flow, 0, skip_empty=False)
    text = (
        "<routes>\n  <vTypeDistribution id=\"mix\">\n"
        + "\n".join(_vtypes(traffic))
        + "\n  </vTypeDistribution>\n"
        f'  <route id="through" edges="{" ".join(MAIN_EDGES)}"/>\n'
        f'  <route id="merge" edges="{RAMP_EDGE} {" ".join(MAIN_EDGES[1:])}"/>\n'
        + "\n".join(flows)
        + "\n</routes>\n"
    )
    path = workdir / "site.rou.xml"
    path.write_text(text)
    return path


def exit_lane_weights(n_lanes: int) -> np.ndarray:
    """``(n_lanes,)`` share of the off-ramp's vehicles that arrive in each main lane (0 = rightmost)."""
    weights = EXIT_LANE_DECAY ** np.arange(n_lanes, dtype=np.float64)
    return weights / weights.sum()


def _flow(flow_id: str, route: str, end: float, per_hour: float, lane: int, skip_empty: bool = True) -> list[str]:
    """A flow of random arrivals (``per_hour`` veh/h) on ``lane`` of the route's first edge.

    A flow of no arrivals is left out unless ``skip_empty`` is false.
    """
    if skip_empty and per_hour <= 0.0:
        return []
    return [
        f'  <flow id="{flow_id}" type="mix" route="{route}" begin="0" end="{end:.2f}" '
        f'probability="{per_hour / 3600.0:.6f}" departLane="{lane}" departSpeed="desired" departPos="base"/>'
    ]


def write_interchange_routes(site: InterchangeSite, traffic: TrafficSpec, duration_s: float, workdir: Path) -> Path:
    """Write the route file of a weaving or exit site: random arrivals on every main lane and the slip road.

    Every main lane's arrivals (``traffic.main_flow``) split between the main carriageway and the
    off-ramp: the off-ramp takes ``site.exit_share`` of all main arrivals at a weaving site and
    ``traffic.ramp_flow`` veh/h at an exit site, spread over the lanes by
    :func:`exit_lane_weights` (at most a lane's whole flow). At a weaving site the slip road's
    arrivals (``traffic.ramp_flow``) split between the main carriageway and the off-ramp by
    ``site.ramp_exit_share``.
    """
    end = WARMUP_S + duration_s
    n = site.n_main_lanes
    exiting = traffic.ramp_flow if site.kind == "exit" else site.exit_share * traffic.main_flow * n
    exit_per_lane = np.minimum(exiting * exit_lane_weights(n), traffic.main_flow)
    flows = []
    for lane in range(n):
        flows += _flow(f"main{lane}", "through", end, traffic.main_flow - exit_per_lane[lane], lane)
        flows += _flow(f"diverge{lane}", "diverge", end, exit_per_lane[lane], lane)
    main_in, _, main_out = MAIN_EDGES
    routes = [
        f'  <route id="through" edges="{main_in} {MAIN_AUX_EDGE} {main_out}"/>',
        f'  <route id="diverge" edges="{main_in} {MAIN_AUX_EDGE} {EXIT_EDGE}"/>',
    ]
    if site.has_slip_road:
        routes += [
            f'  <route id="merge" edges="{RAMP_EDGE} {MAIN_AUX_EDGE} {main_out}"/>',
            f'  <route id="ramp_exit" edges="{RAMP_EDGE} {MAIN_AUX_EDGE} {EXIT_EDGE}"/>',
        ]
        flows += _flow("ramp", "merge", end, traffic.ramp_flow * (1.0 - site.ramp_exit_share), 0)
        flows += _flow("ramp_exit", "ramp_exit", end, traffic.ramp_flow * site.ramp_exit_share, 0)
    text = (
        "<routes>\n  <vTypeDistribution id=\"mix\">\n"
        + "\n".join(_vtypes(traffic, site.lc_strategic))
        + "\n  </vTypeDistribution>\n"
        + "\n".join(routes)
        + "\n"
        + "\n".join(flows)
        + "\n</routes>\n"
    )
    path = workdir / "site.rou.xml"
    path.write_text(text)
    return path
