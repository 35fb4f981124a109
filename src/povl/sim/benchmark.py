"""The embedded default benchmark: a fixed set of simulated recordings split by recording.

Each location has five recordings from free flow to congested; three train, one validates and
one tests, so no track of a test recording is ever seen in training. The default benchmark holds
the three on-ramp sites; the extended one adds the interchange sites (weaving section, exit); the
wide one (:mod:`povl.sim.wide`) is one recording at each of N drawn on-ramp sites. Generation is
deterministic, runs in parallel over recordings and is cached: a manifest holding the hash of the
configuration is written last, and a later call with the same configuration returns at once.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from povl import __version__
from povl.atomic import config_hash, file_sha256, write_json_atomic
from povl.executor import Executor, ordered_map
from povl.sim.generate import RecordingSpec, simulate_recording
from povl.sim.sites import ALL_SITES, SITES
from povl.sim.traffic import TrafficSpec

MANIFEST = "benchmark.json"
GENERATOR_VERSION = 3  # bump when the generator's output changes for the same configuration
# bump when the output of drawn-site (wide) recordings changes for the same configuration; part of
# the configuration only where a drawn site is, so the fixed benchmarks' configurations stay as they were
DRAWN_GENERATOR_VERSION = 1

# (main carriageway veh/h/lane, slip road veh/h) from free flow to congested, and the split
_DEMANDS = (
    ((700.0, 300.0), "train"),
    ((1750.0, 950.0), "train"),
    ((1150.0, 550.0), "train"),
    ((1400.0, 700.0), "val"),
    ((1550.0, 800.0), "test"),
)
DEFAULT_DURATION_S = 360.0


def _recordings(site_names: Sequence[str], duration_s: float) -> list[RecordingSpec]:
    """Five recordings per site (the demands of ``_DEMANDS``), numbered from 1 in site order."""
    specs = []
    for site_index, name in enumerate(site_names):
        for i, ((main_flow, ramp_flow), split) in enumerate(_DEMANDS):
            recording_id = site_index * len(_DEMANDS) + i + 1
            specs.append(
                RecordingSpec(
                    recording_id=recording_id,
                    site=name,
                    traffic=TrafficSpec(main_flow=main_flow, ramp_flow=ramp_flow),
                    duration_s=duration_s,
                    seed=1000 + recording_id,
                    split=split,
                )
            )
    return specs


def default_recordings(duration_s: float = DEFAULT_DURATION_S) -> list[RecordingSpec]:
    """The default benchmark: five recordings for each of the three on-ramp sites."""
    return _recordings(list(SITES), duration_s)


def extended_recordings(duration_s: float = DEFAULT_DURATION_S) -> list[RecordingSpec]:
    """The extended benchmark: the default one (recordings 1-15, the same bytes) plus five recordings
    of each interchange site (16-20 ``weaving``, 21-25 ``exit``).

    At an exit site a demand's slip-road flow is the off-ramp's flow (see :class:`TrafficSpec`).
    """
    return _recordings(list(ALL_SITES), duration_s)


def _config(specs: Sequence[RecordingSpec]) -> dict[str, Any]:
    sites: dict[str, Any] = {name: site.to_json() for name, site in SITES.items()}
    # interchange sites enter the configuration only where used, so the default one is unchanged
    sites.update({s.site: s.resolve_site().to_json() for s in specs if s.site not in SITES})
    config: dict[str, Any] = {
        "generator_version": GENERATOR_VERSION,
        "recordings": [s.to_json() for s in specs],
        "sites": sites,
    }
    if any(s.site_def is not None for s in specs):
        config["drawn_generator_version"] = DRAWN_GENERATOR_VERSION
    return config


def load_manifest(out_dir: Path) -> dict[str, Any] | None:
    """The manifest of a complete benchmark in ``out_dir``, or ``None``."""
    path = out_dir / MANIFEST
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    return manifest if isinstance(manifest, dict) else None


def _is_complete(manifest: dict[str, Any], out_dir: Path, digest: str) -> bool:
    if manifest.get("config_hash") != digest:
        return False
    return all((out_dir / f).is_file() for rec in manifest.get("recordings", []) for f in rec.get("files", []))


def _simulate(args: tuple[RecordingSpec, Path]) -> dict[str, Any]:
    spec, out_dir = args
    return simulate_recording(spec, out_dir)


def generate_benchmark(
    out_dir: str | os.PathLike[str],
    specs: Sequence[RecordingSpec] | None = None,
    workers: int | None = None,
    progress: bool = True,
    executor: Executor | None = None,
) -> tuple[dict[str, Any], bool]:
    """Generate (or reuse) a benchmark; return its manifest and whether it was cached. The recordings
    are simulated on ``workers`` processes, or on ``executor`` (:mod:`povl.executor`: the local pool or
    Ray; the same recordings either way)."""
    out = Path(out_dir)
    specs = list(specs) if specs is not None else default_recordings()
    digest = config_hash(_config(specs))
    manifest = load_manifest(out)
    if manifest is not None and _is_complete(manifest, out, digest):
        return manifest, True
    (out / MANIFEST).unlink(missing_ok=True)
    for stale in ("data", "maps"):
        shutil.rmtree(out / stale, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(spec, out) for spec in specs]
    bar = tqdm(total=len(jobs), desc="simulate", unit="rec", disable=not progress)
    results: list[dict[str, Any]] = []
    for result in ordered_map(_simulate, jobs, executor or Executor(workers=workers)):
        results.append(result)
        bar.update()
    bar.close()
    files = sorted({f for r in results for f in r["files"]})
    manifest = {
        "povl_version": __version__,
        "config_hash": digest,
        "config": _config(specs),
        "recordings": sorted(results, key=lambda r: r["recording_id"]),
        "file_sha256": {f: file_sha256(out / f) for f in files},
    }
    write_json_atomic(out / MANIFEST, manifest)
    return manifest, False


def summarise(manifest: dict[str, Any]) -> list[dict[str, Any]]:
    """Per location: recordings (by split), tracks, merges, exits and hours of driving.

    ``exits`` (tracks that leave on an off-ramp) is a column only where some location has an
    off-ramp, and ``None`` for the locations without one.
    """
    with_exits = any("exits" in rec for rec in manifest["recordings"])
    rows: dict[str, dict[str, Any]] = {}
    for rec in manifest["recordings"]:
        row = rows.setdefault(
            rec["site"],
            {"location": rec["site"], "location_id": rec["location_id"], "recordings": 0,
             "train/val/test": [0, 0, 0], "tracks": 0, "merges": 0,
             **({"exits": None} if with_exits else {}), "driving_hours": 0.0},
        )
        row["recordings"] += 1
        row["train/val/test"][("train", "val", "test").index(rec["split"])] += 1
        row["tracks"] += rec["tracks"]
        row["merges"] += rec["merges"]
        if "exits" in rec:
            row["exits"] = (row["exits"] or 0) + rec["exits"]
        row["driving_hours"] += rec["driving_hours"]
    out = sorted(rows.values(), key=lambda r: r["location_id"])
    for row in out:
        row["train/val/test"] = "/".join(str(v) for v in row["train/val/test"])
        row["driving_hours"] = round(row["driving_hours"], 2)
    return out
