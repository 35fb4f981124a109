"""What a map's road model holds, as numbers, as a picture and as an editable site file (``povl sites``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import yaml

from povl.atomic import write_text_atomic
from povl.road.lanelet_road import bound_points, road_from_site
from povl.road.polyline import line_points, polyline_length
from povl.road.site import SiteLanelets

ROLE_COLOURS = {"main": "#4c72b0", "slip_road": "#55a868", "lane": "#dd8452", "exit_road": "#c44e52"}
KIND_LINESTYLE = {"entry": "-", "weaving": "--", "exit": ":"}


def _length(lanelet_map: Any, ids: list[int]) -> float:
    return polyline_length(bound_points(lanelet_map, ids, "centerline")) if ids else 0.0


def site_summary(lanelet_map: Any, site: SiteLanelets) -> dict[str, Any]:
    """Carriageways, their lanes and ramps with lengths [m], and the lanelets no role names."""
    roads = road_from_site(lanelet_map, site)
    named = {i for c in site.carriageways for i in c.lanelets}
    out: dict[str, Any] = {"carriageways": [], "unmodelled_lanelets": sorted(
        ll.id for ll in lanelet_map.laneletLayer if ll.id not in named)}
    for carriageway, road in zip(site.carriageways, roads, strict=True):
        out["carriageways"].append({
            "name": carriageway.name,
            "main_lanes": len(carriageway.main_lanes),
            "length_m": round(road.main_path.length, 1),
            "lane_lengths_m": [round(_length(lanelet_map, lane), 1) for lane in carriageway.main_lanes],
            "ramps": [
                {"name": r.name, "kind": r.kind,
                 "slip_road_m": round(_length(lanelet_map, r.slip_road), 1),
                 "lane_m": round(_length(lanelet_map, r.lane), 1),
                 "exit_road_m": round(_length(lanelet_map, r.exit_road), 1),
                 "beside_s_m": [round(v, 1) for v in model.beside_range]}
                for r, model in zip(carriageway.ramps, road.ramps, strict=True)
            ],
        })
    return out


def summary_text(summary: dict[str, Any]) -> str:
    """The summary as a few lines of plain text."""
    lines = []
    for c in summary["carriageways"]:
        lines.append(f"{c['name']}: {c['main_lanes']} main lanes, {c['length_m']:.0f} m "
                     f"(lane lengths {', '.join(f'{v:.0f}' for v in c['lane_lengths_m'])} m), "
                     f"{len(c['ramps'])} ramps")
        for r in c["ramps"]:
            lines.append(f"  {r['name']:<10} {r['kind']:<8} slip road {r['slip_road_m']:6.0f} m, "
                         f"lane {r['lane_m']:6.0f} m, exit road {r['exit_road_m']:6.0f} m, "
                         f"beside s = {r['beside_s_m'][0]:.0f}..{r['beside_s_m'][1]:.0f} m")
    lines.append(f"lanelets in no role: {len(summary['unmodelled_lanelets'])}")
    return "\n".join(lines)


def plot_site(lanelet_map: Any, site: SiteLanelets | None, path: Path, title: str) -> None:
    """Draw every lanelet, coloured by its role, with the reference paths and each ramp's name."""
    from povl.atomic import save_png

    fig, ax = plt.subplots(figsize=(12, 8))
    for ll in lanelet_map.laneletLayer:
        for side in ("leftBound", "rightBound"):
            pts = line_points(getattr(ll, side))
            ax.plot(pts[:, 0], pts[:, 1], color="0.8", lw=0.5, zorder=1)
    handles = {}
    if site is not None:
        roads = road_from_site(lanelet_map, site)
        for carriageway, road in zip(site.carriageways, roads, strict=True):
            for lane in carriageway.main_lanes:
                pts = bound_points(lanelet_map, lane, "centerline")
                handles["main lane"], = ax.plot(pts[:, 0], pts[:, 1], color=ROLE_COLOURS["main"], lw=1.2, zorder=2)
            ref = road.main_path.points
            handles["reference path"], = ax.plot(ref[:, 0], ref[:, 1], color="k", lw=0.6, ls="--", zorder=3)
            for ramp, model in zip(carriageway.ramps, road.ramps, strict=True):
                for role in ("slip_road", "lane", "exit_road"):
                    ids = getattr(ramp, role)
                    if ids:
                        pts = bound_points(lanelet_map, ids, "centerline")
                        handles[role.replace("_", " ")], = ax.plot(
                            pts[:, 0], pts[:, 1], color=ROLE_COLOURS[role], lw=2.0,
                            ls=KIND_LINESTYLE[ramp.kind], zorder=4)
                x, y = model.path.to_cartesian(0.0, 0.0)
                ax.annotate(f"{carriageway.name}\n{ramp.name}", (float(x), float(y)), fontsize=8,
                            xytext=(8, -18), textcoords="offset points")
    else:
        for ll in lanelet_map.laneletLayer:
            pts = line_points(ll.centerline)
            mid = pts[len(pts) // 2]
            ax.annotate(str(ll.id), mid, fontsize=6, color="0.3")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title + "  (entry —, weaving --, exit ··)", fontsize=10)
    if handles:
        ax.legend(handles.values(), handles.keys(), fontsize=8, loc="best")
    save_png(fig, path)


def write_site_file(site: SiteLanelets, path: Path, map_name: str) -> None:
    """Write ``site`` as a schema-2 site file with a header saying where it belongs."""
    header = (f"# povl site file for {map_name}, derived from the map by `povl sites`.\n"
              f"# Check it against the picture, edit it, and save it as maps/sites/{Path(map_name).stem}.yaml\n"
              "# beside the dataset's maps/lanelet2/ folder; the schema is in docs/site-file.md.\n")
    body = {"name": Path(map_name).stem, **site.to_json()}
    write_text_atomic(path, header + yaml.safe_dump(body, sort_keys=False, default_flow_style=None))


def write_skeleton_site_file(lanelet_map: Any, path: Path, map_name: str, reason: str) -> None:
    """A site file to fill in by hand for a map that does not derive: every lanelet id listed."""
    ids = sorted(ll.id for ll in lanelet_map.laneletLayer)
    header = (f"# povl site file for {map_name}: it could not be derived ({reason}).\n"
              "# Fill in the lanelet ids of every role (docs/site-file.md); the picture written beside it\n"
              "# shows each lanelet's id. Lanelets of the map:\n"
              + "".join(f"#   {' '.join(map(str, ids[i:i + 12]))}\n" for i in range(0, len(ids), 12)))
    body = {"schema_version": 2, "name": Path(map_name).stem,
            "carriageways": [{"name": "carriageway-0", "main_lanes": [[]], "ramps": []}]}
    write_text_atomic(path, header + yaml.safe_dump(body, sort_keys=False, default_flow_style=None))


def derive_site(map_path: Path, site_file: Path | None = None, write_path: Path | None = None,
                png_path: Path | None = None) -> dict[str, Any]:
    """``povl sites``: derive the lane roles of the lanelet2 map ``map_path`` (or check ``site_file``
    against it), draw them to ``png_path`` and write the derived site file to ``write_path`` (defaults:
    ``<map name>.png`` and ``<map name>.yaml`` in the current folder, never over an existing site
    file). A map that does not derive gets a skeleton site file and picture, and the error.

    Returns the summary (:func:`site_summary`) with the paths written (``site_file``, ``png``).
    """
    from povl.data.lanelet_io import load_lanelet_map_centred
    from povl.errors import PovlInputError
    from povl.road.derive import derive_site_lanelets
    from povl.road.site import read_site_file

    lanelet_map = load_lanelet_map_centred(map_path)
    if site_file is None and write_path is None and Path(f"{map_path.stem}.yaml").exists():
        raise PovlInputError(f"{map_path.stem}.yaml exists (an edited site file?): pass --write FILE to choose "
                             "where the derived one goes, or --site FILE to check it")
    write_path = write_path or Path(f"{map_path.stem}.yaml")
    png_path = png_path or Path(f"{map_path.stem}.png")
    if site_file is not None:
        site = read_site_file(site_file, lanelet_map)
    else:
        try:
            site = derive_site_lanelets(lanelet_map, str(map_path))
        except PovlInputError as exc:
            write_skeleton_site_file(lanelet_map, write_path, map_path.name, str(exc).split(";")[0])
            plot_site(lanelet_map, None, png_path, f"{map_path.name}: lanelet ids")
            raise PovlInputError(f"{exc} (wrote a skeleton {write_path} and {png_path})") from None
    summary = site_summary(lanelet_map, site)
    if site_file is None:
        write_site_file(site, write_path, map_path.name)
    plot_site(lanelet_map, site, png_path, map_path.name)
    return {**summary, "site_file": None if site_file is not None else str(write_path), "png": str(png_path)}
