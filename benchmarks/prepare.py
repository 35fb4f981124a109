"""Throughput of ``povl prepare`` on one 20-minute, 25 Hz recording (prints JSON).

exiD format: a recording of the default generator (site curved-3lane, 1300 veh/h/lane, 650 veh/h on
the slip road: about 1,600 tracks). highD format: ``shared/tools/make_highd.py --minutes 20`` (seed 42,
both driving directions). The recording is generated once into ``--work`` and reused; the timed
run is a cold prepare (no cache) in a child process, so its peak memory is measured alone.

``--site weaving`` (or ``exit``) times a site with another layout; ``--derive`` sets its site file
aside so that the road model is derived from the lanelet2 map inside the timed run.

Usage: python benchmarks/prepare.py --format exid|highd [--site NAME] [--derive] [--work povl_data/bench]
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

from machine import machine

REPO = Path(__file__).resolve().parents[1]
MAKE_HIGHD = REPO.parent / "shared" / "tools" / "make_highd.py"


def recording(fmt: str, work: Path, minutes: float, site: str) -> Path:
    """Folder of the benchmark recording, generated on first use."""
    folder = work / (f"{fmt}_{minutes:g}min" if fmt == "highd" or site == "curved-3lane" else f"{site}_{minutes:g}min")
    if (folder / "data" / "01_tracks.csv").is_file():
        return folder
    if fmt == "exid":
        from povl.sim import RecordingSpec, TrafficSpec, generate_benchmark

        spec = RecordingSpec(1, site, TrafficSpec(1300.0, 650.0), minutes * 60.0, seed=42)
        generate_benchmark(folder, [spec], workers=1, progress=False)
    else:
        (folder / "data").mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, str(MAKE_HIGHD), "--out", str(folder / "data"), "--minutes", str(minutes)],
                       check=True)
    return folder


CHILD = """
import json, sys, time
from pathlib import Path
from povl.features import prepare
t0 = time.perf_counter()
manifest, cached = prepare(Path(sys.argv[1]), Path(sys.argv[2]), splits_file=Path(sys.argv[3]), workers=1,
                           progress=False)
print(json.dumps({"wall_s": time.perf_counter() - t0, "cached": cached, "records": manifest["recordings"]}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--format", choices=("exid", "highd"), default="exid")
    parser.add_argument("--work", type=Path, default=REPO / "povl_data" / "bench")
    parser.add_argument("--minutes", type=float, default=20.0)
    parser.add_argument("--site", default="curved-3lane", help="exiD: generator site (weaving, exit, ...)")
    parser.add_argument("--derive", action="store_true",
                        help="exiD: derive the road model from the map (the site file is set aside)")
    args = parser.parse_args()
    folder = recording(args.format, args.work, args.minutes, args.site)
    site_files = sorted((folder / "maps" / "sites").glob("*.yaml")) if args.format == "exid" else []
    for site_file in site_files if args.derive else []:
        site_file.rename(site_file.with_suffix(".yaml.aside"))
    out = args.work / f"prepared_{args.format}"
    shutil.rmtree(out, ignore_errors=True)
    splits = args.work / "splits_train.yaml"
    splits.write_text("train: [1]\n")
    with open(folder / "data" / "01_tracks.csv", "rb") as handle:
        source_rows = sum(chunk.count(b"\n") for chunk in iter(lambda: handle.read(1 << 24), b"")) - 1
    start = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-c", CHILD, str(folder), str(out), str(splits)],
                              check=True, capture_output=True, text=True)
    finally:
        for site_file in site_files if args.derive else []:
            site_file.with_suffix(".yaml.aside").rename(site_file)
    total = time.perf_counter() - start
    child = json.loads(proc.stdout)
    record = child["records"][0]
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    size_mb = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 2**20
    print(json.dumps({
        "benchmark": f"prepare_{args.format}", **machine(),
        "recording_minutes": args.minutes,
        "site": args.site if args.format == "exid" else "make_highd",
        "road_model": "derived from the map" if args.derive else "site file" if site_files else "lane markings",
        "tracks": record["tracks"],
        "source_rows_25hz": source_rows,
        "rows_5hz": record["rows"],
        "samples": record["samples"],
        "prepare_s": round(child["wall_s"], 2),
        "process_s": round(total, 2),
        "tracks_per_s": round(record["tracks"] / child["wall_s"], 1),
        "source_rows_per_s": round(source_rows / child["wall_s"]),
        "peak_rss_mb": round(peak_mb, 1),
        "output_mb": round(size_mb, 1),
    }, indent=2))


if __name__ == "__main__":
    main()
