"""Fingerprint what the prediction and planning commands write, to show a refactor left behaviour unchanged.

Runs, through the CLI, ``povl prepare`` on the default, the extended and a four-recording wide benchmark
and ``povl plan`` (replay with ``--log-steps --sensitivity --fixed-model``, and the SUMO world with
``--log-steps --fixed-model``) on the prepared default benchmark, then writes ``fingerprint.json``: the
SHA-256 of every prepared ``.npy``, of ``scenarios.csv``, of ``steps.csv`` without its wall-time
columns, of every array of every scenario log, of ``metrics.json`` and ``table.md`` without timing
fields, and of every figure. ``--compare A B`` prints what differs between two fingerprints (JSON)
and exits non-zero if anything does.

Usage (before and after a change, on the same machine)::

    python benchmarks/behaviour_snapshot.py --work runs/snapshot-before
    python benchmarks/behaviour_snapshot.py --work runs/snapshot-after
    python benchmarks/behaviour_snapshot.py --compare runs/snapshot-before runs/snapshot-after

The wide benchmark's four recordings are simulated once into ``--data-cache`` and shared by both
runs (the simulator is not what is compared). Resumable: a stage whose output exists is skipped.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

TIMING = re.compile(r"(_ms|_s_wall|time_s|wall|elapsed|seconds)$")
WALL_COLUMNS = ("solve_ms", "plan_ms")
REPLAY_SCENARIOS, SUMO_SCENARIOS = 24, 6


def _povl(*args: str) -> None:
    """Run one ``povl`` command on one worker; a failure stops the snapshot."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    subprocess.run([sys.executable, "-m", "povl", *args], check=True, env=env, stdout=subprocess.DEVNULL)


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _array_sha(array: np.ndarray) -> str:
    header = f"{array.dtype.str}{array.shape}".encode()
    return _sha(header + np.ascontiguousarray(array).tobytes())


def _without_timing(value: object) -> object:
    """``value`` (parsed JSON) with every timing field dropped."""
    if isinstance(value, dict):
        return {k: _without_timing(v) for k, v in value.items() if not TIMING.search(str(k))}
    if isinstance(value, list):
        return [_without_timing(v) for v in value]
    return value


def _table_without_timing(markdown: str) -> bytes:
    """``table.md`` with the cells of timing columns (headers ending in ``ms``) dropped, compared word by
    word: a ``|`` inside a header cell, escaped or not, does not count (tables written before the
    escaping compare equal)."""
    out, timing = [], []
    for line in markdown.splitlines():
        if not line.startswith("|"):
            out.append(line)
            timing = []
            continue
        cells = [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]
        if not timing:  # a header row
            timing = [bool(re.search(r"ms$", c)) for c in cells]
        kept = " ".join(c for c, drop in zip(cells, timing, strict=False) if not drop)
        out.append(" ".join(kept.replace("|", " ").replace("\\", "").split()))  # cell borders do not count
    return "\n".join(out).encode()


def run_stages(work: Path, data_cache: Path, model: str, fixed_model: str) -> None:
    """Prepare the three benchmarks and run the two studies under ``work`` (skipping finished stages)."""
    wide = data_cache / "wide4"
    if not (wide / "benchmark.json").is_file():
        _povl("simulate", "--wide", "4", "--minutes", "2", "--out", str(wide), "--workers", "1")
    for name, folder in (("default", "povl_data/benchmark"), ("extended", "povl_data/benchmark-extended"),
                         ("wide4", str(wide))):
        out = work / f"prepared-{name}"
        if not (out / ".done").is_file():
            _povl("prepare", "--data", folder, "--out", str(out), "--workers", "1")
            (out / ".done").touch()
    studies = {
        "replay": ["--max-scenarios", str(REPLAY_SCENARIOS), "--sensitivity"],
        "sumo": ["--max-scenarios", str(SUMO_SCENARIOS), "--world", "sumo"],
    }
    for name, extra in studies.items():
        out = work / f"plan-{name}"
        if not (out / "metrics.json").is_file():
            _povl("plan", "--data", str(work / "prepared-default"), "--model", model, "--fixed-model", fixed_model,
                  "--log-steps", "--workers", "1", "--out", str(out), *extra)


def fingerprint(work: Path) -> dict[str, str]:
    """Name -> SHA-256 of everything the compared outputs hold (timing removed)."""
    prints: dict[str, str] = {}
    for npy in sorted(work.glob("prepared-*/**/*.npy")):
        prints[str(npy.relative_to(work))] = _sha(npy.read_bytes())
    for study in sorted(work.glob("plan-*")):
        name = study.name
        prints[f"{name}/scenarios.csv"] = _sha((study / "scenarios.csv").read_bytes())
        steps = pd.read_csv(study / "steps.csv")
        steps = steps.drop(columns=[c for c in WALL_COLUMNS if c in steps.columns])
        prints[f"{name}/steps.csv"] = _sha(steps.to_csv(index=False).encode())
        metrics = _without_timing(json.loads((study / "metrics.json").read_text(encoding="utf-8")))
        prints[f"{name}/metrics.json"] = _sha(json.dumps(metrics, sort_keys=True).encode())
        prints[f"{name}/table.md"] = _sha(_table_without_timing((study / "table.md").read_text(encoding="utf-8")))
        for log in sorted((study / "log").glob("*.npz")):
            with np.load(log, allow_pickle=False) as archive:
                for key in sorted(archive.files):
                    prints[f"{name}/log/{log.name}/{key}"] = _array_sha(archive[key])
        for png in sorted(study.glob("figures/*.png")):
            prints[f"{name}/figures/{png.name}"] = _sha(png.read_bytes())
    return prints


def compare(before: Path, after: Path) -> dict[str, object]:
    """What differs between two fingerprints: missing, added and changed names."""
    a = json.loads((before / "fingerprint.json").read_text(encoding="utf-8"))
    b = json.loads((after / "fingerprint.json").read_text(encoding="utf-8"))
    return {
        "compared": len(a), "missing_after": sorted(set(a) - set(b)), "added_after": sorted(set(b) - set(a)),
        "changed": sorted(k for k in set(a) & set(b) if a[k] != b[k]),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, help="Folder of this snapshot's outputs.")
    parser.add_argument("--data-cache", type=Path, default=Path("runs/snapshot-data"),
                        help="Where the wide benchmark's recordings are simulated once.")
    parser.add_argument("--model", default="checkpoints/small")
    parser.add_argument("--fixed-model", default="checkpoints/small-fixed15")
    parser.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    args = parser.parse_args()
    if args.compare:
        result = compare(*args.compare)
        print(json.dumps(result, indent=2))
        return int(bool(result["missing_after"] or result["changed"]))
    if args.work is None:
        parser.error("--work or --compare is required")
    run_stages(args.work, args.data_cache, args.model, args.fixed_model)
    prints = fingerprint(args.work)
    buffer = io.StringIO()
    json.dump(prints, buffer, indent=1, sort_keys=True)
    (args.work / "fingerprint.json").write_text(buffer.getvalue(), encoding="utf-8")
    print(json.dumps({"work": str(args.work), "fingerprinted": len(prints)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
