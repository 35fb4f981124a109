"""Online prediction: frames of tracked vehicles in, forecasts for every vehicle out."""

from povl.online.frame import Frame, recording_frames
from povl.online.scene import Observations, OnlineScene

__all__ = ["Frame", "Observations", "OnlineScene", "recording_frames"]
