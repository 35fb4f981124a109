"""Generating highway recordings (on-ramps, weaving sections, exits) with Eclipse SUMO, written in the exiD format."""

from povl.data.tracking_noise import TrackingNoise
from povl.sim.benchmark import default_recordings, extended_recordings, generate_benchmark, summarise
from povl.sim.generate import RecordingSpec, simulate_recording
from povl.sim.random_sites import SiteRanges, draw_sites
from povl.sim.sites import ALL_SITES, INTERCHANGE_SITES, SITES, Bottleneck, DrawnSite, InterchangeSite, Site
from povl.sim.traffic import DriverMix, TrafficSpec
from povl.sim.wide import wide_recordings, wide_summary

__all__ = [
    "ALL_SITES",
    "INTERCHANGE_SITES",
    "SITES",
    "Bottleneck",
    "DrawnSite",
    "DriverMix",
    "InterchangeSite",
    "RecordingSpec",
    "Site",
    "SiteRanges",
    "TrackingNoise",
    "TrafficSpec",
    "default_recordings",
    "draw_sites",
    "extended_recordings",
    "generate_benchmark",
    "simulate_recording",
    "summarise",
    "wide_recordings",
    "wide_summary",
]
