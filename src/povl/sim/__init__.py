"""Generating highway-merge recordings with Eclipse SUMO, written in the exiD format."""

from povl.sim.benchmark import default_recordings, generate_benchmark, summarise
from povl.sim.generate import RecordingSpec, simulate_recording
from povl.sim.sites import SITES, Site
from povl.sim.traffic import TrafficSpec

__all__ = [
    "SITES",
    "RecordingSpec",
    "Site",
    "TrafficSpec",
    "default_recordings",
    "generate_benchmark",
    "simulate_recording",
    "summarise",
]
