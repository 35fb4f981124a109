"""The straight road of a highD recording, one per driving direction."""

from __future__ import annotations

import numpy as np

from povl.road.frenet import ReferencePath
from povl.road.model import RoadModel

EXTENT_M = 5000.0


def road_from_markings(markings: np.ndarray) -> RoadModel:
    """Road model of a straight carriageway driven towards +x.

    Args:
        markings: ``(n + 1,)`` lane-marking ``y`` [m], ascending (right road edge to left).

    ``s`` is ``x`` [m]; ``d`` [m] is measured from the right road edge. There is no ramp.
    """
    y0 = float(markings[0])
    main = ReferencePath([[-EXTENT_M, y0], [EXTENT_M, y0]], s_origin=EXTENT_M)
    grid = np.array([-EXTENT_M, EXTENT_M])
    offsets = np.asarray(markings, dtype=np.float64) - y0
    boundaries = np.repeat(np.concatenate([[0.0], offsets])[:, None], 2, axis=1)
    return RoadModel(main, grid, boundaries)
