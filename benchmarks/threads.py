"""Training and inference speed of `small` with each thread setting, alone and beside a busy process
(prints JSON).

Every setting runs in a fresh process (OpenMP reads its wait policy at start): PyTorch intra-op
threads 1..cores, OpenMP's default (active) or passive wait policy, and ``auto`` (the project's
policy, :func:`povl.threads.configure_threads`: the cores not busy at start). "Busy" starts one
unpinned busy loop for the duration, as a laptop's other work would take a core. Reported: seconds
per training step (batch of the `small` preset, forward, backward, Adam) and per forward pass of
4,096 samples, median of the timed repeats, and each setting's busy speed as a share of the best
quiet setting's.

Usage: python benchmarks/threads.py [--data povl_data/prepared-combined] [--steps 30]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from machine import machine

CHILD = r"""
import json, sys, time
import numpy as np
import torch
from povl.threads import configure_threads
threads = sys.argv[2]
used = configure_threads(None if threads == "auto" else int(threads))
from povl.features import FeatureConfig, open_prepared
from povl.features.split_samples import SplitSamples
from povl.models import MODEL_PRESETS, POVL, TRAIN_PRESETS
manifest, recordings = open_prepared(sys.argv[1])
split = SplitSamples([r for r in recordings if r.split == "train"], FeatureConfig.from_json(manifest["config"]))
batch_size = TRAIN_PRESETS["small"].batch_size
rng = np.random.default_rng(0)
torch.manual_seed(0)
model = POVL(MODEL_PRESETS["small"])
optimiser = torch.optim.Adam(model.parameters(), 1e-3)
def tensors(n):
    batch, _ = split.batch(split.draw(rng, n))
    return (torch.from_numpy(batch.observation), torch.from_numpy(batch.padding_mask),
            torch.from_numpy(batch.future))
steps = int(sys.argv[3])
train_batches = [tensors(batch_size) for _ in range(4)]
times = []
for i in range(steps + 3):
    obs, mask, future = train_batches[i % 4]
    start = time.perf_counter()
    params = model(obs, mask, future)
    loss = ((params[..., :2] - future) ** 2).mean()
    optimiser.zero_grad()
    loss.backward()
    optimiser.step()
    times.append(time.perf_counter() - start)
forward = []
obs, mask, _ = tensors(4096)
model.eval()
with torch.inference_mode():
    for _ in range(steps // 3 + 2):
        start = time.perf_counter()
        model(obs, mask)
        forward.append(time.perf_counter() - start)
print(json.dumps({"threads": used, "train_step_s": sorted(times[3:]), "forward_s": sorted(forward[2:])}))
"""

BUSY = "while True:\n    pass\n"


def run_setting(data: Path, threads: str, passive: bool, busy: bool, steps: int) -> dict[str, object]:
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    if passive:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    loop = subprocess.Popen([sys.executable, "-c", BUSY]) if busy else None
    try:
        if loop is not None:
            time.sleep(0.5)
        out = subprocess.run([sys.executable, "-c", CHILD, str(data), threads, str(steps)], env=env,
                             capture_output=True, text=True, check=True).stdout
    finally:
        if loop is not None:
            loop.kill()
            loop.wait()
    result = json.loads(out.strip().splitlines()[-1])
    return {"threads": threads, "threads_used": result["threads"], "wait_policy": "passive" if passive else "default",
            "busy_core": busy, "train_step_s": round(statistics.median(result["train_step_s"]), 4),
            "forward_4096_s": round(statistics.median(result["forward_s"]), 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("povl_data") / "prepared-combined")
    parser.add_argument("--steps", type=int, default=30)
    args = parser.parse_args()
    cores = len(os.sched_getaffinity(0))
    settings = [(str(t), False) for t in range(1, cores + 1)] + [(str(cores), True), ("auto", False)]
    rows = [run_setting(args.data, threads, passive, busy, args.steps)
            for busy in (False, True) for threads, passive in settings]
    best = {key: min(r[key] for r in rows if not r["busy_core"]) for key in ("train_step_s", "forward_4096_s")}
    for row in rows:
        row["train_speed_vs_best_quiet"] = round(best["train_step_s"] / row["train_step_s"], 3)
        row["forward_speed_vs_best_quiet"] = round(best["forward_4096_s"] / row["forward_4096_s"], 3)
    print(json.dumps({"benchmark": "threads", **machine(), "data": str(args.data), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
