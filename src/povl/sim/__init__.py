"""Generating highway recordings (on-ramps, weaving sections, exits) with Eclipse SUMO, written in the exiD format."""

from povl.sim.benchmark import default_recordings, extended_recordings, generate_benchmark, summarise
from povl.sim.generate import RecordingSpec, simulate_recording
from povl.sim.sites import ALL_SITES, INTERCHANGE_SITES, SITES, InterchangeSite, Site
from povl.sim.traffic import TrafficSpec

__all__ = [
    "ALL_SITES",
    "INTERCHANGE_SITES",
    "SITES",
    "InterchangeSite",
    "RecordingSpec",
    "Site",
    "TrafficSpec",
    "default_recordings",
    "extended_recordings",
    "generate_benchmark",
    "simulate_recording",
    "summarise",
]
