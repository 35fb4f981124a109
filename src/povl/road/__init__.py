"""Road model of a merge site: reference paths and their Frenet frames."""

from povl.road.frenet import ReferencePath

__all__ = ["ReferencePath"]
