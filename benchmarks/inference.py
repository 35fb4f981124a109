"""POVL inference time for the 64 target vehicles of one scene, per backend (prints JSON).

Per preset (paper, small), one-pass decoder:

* ``eager``: ``POVL.forward`` with autograd on (the reference of every ratio and deviation);
* ``inference_mode``: the same under ``torch.inference_mode`` (PyTorch's fused encoder fast path);
* ``precomputed``: :class:`~povl.models.fast.FastPOVL`, the first decoder layer's input-independent
  part (self-attention over the learned queries, its norm, the cross-attention's query projection)
  computed once;
* ``autocast_bf16``: ``POVL.forward`` under ``torch.autocast("cpu", torch.bfloat16)``;
* ``precomputed_bf16``: ``FastPOVL`` with bfloat16 weights and activations (AMX / AVX512_BF16);
  both bf16 rows only where the CPU has AMX-BF16 or AVX512_BF16;
* ``ort_fp32``, ``ort_int8``: the exported model in ONNX Runtime (CPU provider, graph optimisation
  ALL), int8 by dynamic quantisation (:func:`~povl.models.export.export_onnx`).

And, as before, ``eager`` and ``inference_mode`` for the autoregressive decoder (key/value cache).

Each time is the median [ms] of ``--repeats`` calls after warm-up, taken in rounds over the
backends of a preset so that load from other processes falls on all of them alike (:func:`timed`).
``speedup_vs_eager`` is eager's time over the row's; ``max_mean_deviation_m`` the largest
difference of the predicted means from eager's. Inputs: :func:`~povl.models.export.example_inputs` (features around
the normalisation statistics, existence flags 0/1, lengths 2..15). Weights are untrained except the
head's output layer, drawn ``N(0, 1/d_model)`` so that the means depend on the network (an untrained head
predicts exactly the constant-velocity prior, which every backend would reproduce); timing does
not depend on the values. ``fp32_peak_share``: multiply-adds per second (from the configuration,
:func:`~povl.models.fast.multiply_adds`) over the CPU's float32 peak, ``cores x FMA units x lanes x
clock``, with 2 FMA units, 16 lanes with AVX-512 (8 with AVX2 only) and the clock lscpu reports
(max MHz, else the current); a rough bound (turbo and AVX-512 down-clocking ignored), and for the
bf16 and int8 rows only a yardstick (their units are wider).

Usage: python benchmarks/inference.py [--vehicles 64] [--repeats 20] [--threads 2] [--modes K]
"""

from __future__ import annotations

import os

# one OpenBLAS thread: numpy's BLAS threads otherwise spin between calls and take the cores from
# PyTorch's (the features' numpy work runs between predictions); set before numpy is imported
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from machine import machine
from povl.features import FEATURE_VERSION
from povl.models import MODEL_PRESETS, POVL, ModelConfig
from povl.models.export import OnnxPredictor, example_inputs, export_onnx
from povl.models.fast import FastPOVL, multiply_adds

FMA_UNITS = 2
WARMUP = 3
ROUNDS = 4


def cpu_flags() -> set[str]:
    """The CPU's feature flags (``/proc/cpuinfo``)."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="ascii", errors="replace")
    except OSError:
        return set()
    return set(next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), []))


def clock_ghz() -> float | None:
    """The clock lscpu reports: its max MHz, else the current MHz of ``/proc/cpuinfo``."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        mhz = [line.split(":", 1)[1] for line in out.splitlines() if line.startswith("CPU max MHz")]
        if mhz:
            return float(mhz[0]) / 1000.0
        text = Path("/proc/cpuinfo").read_text(encoding="ascii", errors="replace")
        current = [line.split(":", 1)[1] for line in text.splitlines() if line.startswith("cpu MHz")]
        return float(current[0]) / 1000.0 if current else None
    except (OSError, subprocess.CalledProcessError, ValueError):
        return None


def fp32_peak(cores: int, flags: set[str]) -> dict[str, object]:
    """The float32 multiply-add peak, ``cores x FMA units x lanes x clock``, and how it was estimated."""
    lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
    ghz = clock_ghz()
    peak = None if ghz is None else cores * FMA_UNITS * lanes * ghz
    return {"cores": cores, "fma_units": FMA_UNITS, "fp32_lanes": lanes, "clock_ghz": ghz,
            "fp32_peak_gmacs": peak, "avx512": "avx512f" in flags}


def has_bf16(flags: set[str]) -> bool:
    """Whether the CPU has bfloat16 matrix or dot-product units (AMX-BF16 or AVX512_BF16)."""
    return bool({"amx_bf16", "avx512_bf16"} & flags)


def timed(backends: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median wall time [ms] of each backend over ``repeats`` calls.

    The calls run in ``ROUNDS`` rounds; in each, every backend in turn makes one untimed call, then
    its share of the timed ones. Load from other processes thus falls on all backends alike, and a
    backend's timed calls never follow another backend's directly (threads that spin after a call,
    ONNX Runtime's and OpenMP's, would slow the next backend's first call).
    """
    for fn in backends.values():
        for _ in range(WARMUP):
            fn()
    times: dict[str, list[float]] = {name: [] for name in backends}
    per_round = -(-repeats // ROUNDS)
    for _ in range(ROUNDS):
        for name, fn in backends.items():
            fn()
            for _ in range(per_round):
                start = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - start)
    return {name: float(np.median(t)) * 1000.0 for name, t in times.items()}


def benchmark_model(config: ModelConfig) -> POVL:
    """Untrained weights but for the head's output layer (``N(0, 1/d_model)``), eval mode."""
    torch.manual_seed(0)
    model = POVL(config).eval()
    last = model.head[-1] if isinstance(model.head, torch.nn.Sequential) else model.head
    with torch.no_grad():
        last.weight.normal_(0.0, config.d_model**-0.5)
    return model


def one_pass_backends(model: POVL, obs: torch.Tensor, mask: torch.Tensor, folder: Path, threads: int,
                      bf16: bool, onnx: bool) -> dict[str, tuple[Callable[[], torch.Tensor | np.ndarray], bool]]:
    """Each backend's call and whether it runs the precomputed-constant model: the PyTorch ones, or
    (``onnx``) the ONNX Runtime ones."""
    fast = FastPOVL(model)

    def under_inference(fn: Callable[[], torch.Tensor]) -> Callable[[], torch.Tensor]:
        def call() -> torch.Tensor:
            with torch.inference_mode():
                return fn()
        return call

    backends: dict[str, tuple[Callable[[], torch.Tensor | np.ndarray], bool]] = {
        "eager": (lambda: model(obs, mask), False),
        "inference_mode": (under_inference(lambda: model(obs, mask)), False),
        "precomputed": (under_inference(lambda: fast(obs, mask)), True),
    }
    if bf16:
        fast_bf16 = FastPOVL(model, torch.bfloat16)

        def autocast() -> torch.Tensor:
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
                return model(obs, mask)

        backends["autocast_bf16"] = (autocast, False)
        backends["precomputed_bf16"] = (under_inference(lambda: fast_bf16(obs, mask)), True)
    if not onnx:
        return backends
    backends = {}
    meta = {"model": model.config.to_json(), "feature_version": FEATURE_VERSION}
    for precision in ("fp32", "int8"):
        path = folder / f"{precision}.onnx"
        export_onnx(model, meta, path, precision)
        predictor = OnnxPredictor(path, threads=threads)
        backends[f"ort_{precision}"] = (lambda p=predictor: p.params(obs.numpy(), mask.numpy()), True)
    return backends


def one_pass_rows(preset: str, args: argparse.Namespace, peak: float | None, bf16: bool, onnx: bool,
                  eager_ms: dict[str, float]) -> list[dict[str, object]]:
    """The one-pass rows of the PyTorch backends, or (``onnx``) of the ONNX Runtime ones; the
    PyTorch pass records eager's time in ``eager_ms`` for the ratios of the other pass."""
    model = benchmark_model(replace(MODEL_PRESETS[preset], modes=args.modes))
    obs, mask = example_inputs(model, args.vehicles, seed=0)
    with torch.inference_mode():
        reference = np.asarray(model(obs, mask).float())
    with tempfile.TemporaryDirectory() as tmp:
        backends = one_pass_backends(model, obs, mask, Path(tmp), args.threads, bf16, onnx)
        ms = timed({name: fn for name, (fn, _) in backends.items()}, args.repeats)
        with torch.inference_mode():
            outputs = {name: np.asarray(torch.as_tensor(fn()).float()) for name, (fn, _) in backends.items()}
    eager_ms.setdefault(preset, ms.get("eager", np.nan))
    rows = []
    for name, (_, precomputed) in backends.items():
        macs = multiply_adds(model.config, len(obs), precomputed)
        rows.append({
            "preset": preset, "decoder": "one_pass", "modes": model.config.modes, "backend": name,
            "parameters": sum(p.numel() for p in model.parameters()),
            "ms": round(ms[name], 2), "speedup_vs_eager": round(eager_ms[preset] / ms[name], 2),
            "max_mean_deviation_m": float(np.abs(outputs[name][..., :2] - reference[..., :2]).max()),
            "multiply_adds": macs,
            "fp32_peak_share": None if peak is None else round(macs / (ms[name] * 1e-3) / (peak * 1e9), 3),
        })
    return rows


def autoregressive_rows(preset: str, vehicles: int, repeats: int, modes: int = 1) -> list[dict[str, object]]:
    model = benchmark_model(replace(MODEL_PRESETS[preset], decoder="autoregressive", modes=modes))
    obs, mask = example_inputs(model, vehicles, seed=0)

    def inference() -> torch.Tensor:
        with torch.inference_mode():
            return model(obs, mask)

    ms = timed({"eager": lambda: model(obs, mask), "inference_mode": inference}, max(3, repeats // 5))
    with torch.no_grad():
        reference = model(obs, mask)
    deviation = float((inference() - reference)[..., :2].abs().max())
    return [{"preset": preset, "decoder": "autoregressive", "modes": modes, "backend": name,
             "parameters": sum(p.numel() for p in model.parameters()), "ms": round(ms[name], 2),
             "speedup_vs_eager": round(ms["eager"] / ms[name], 2),
             "max_mean_deviation_m": 0.0 if name == "eager" else deviation} for name in ms]


def fastest(results: list[dict[str, object]]) -> dict[str, dict[str, object]]:
    """Per preset the quickest one-pass backend: its name, time [ms] and speed-up over eager."""
    best: dict[str, dict[str, object]] = {}
    for row in results:
        preset = str(row["preset"])
        if row["decoder"] == "one_pass" and (preset not in best or row["ms"] < best[preset]["ms"]):
            best[preset] = {"backend": row["backend"], "ms": row["ms"], "speedup_vs_eager": row["speedup_vs_eager"]}
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--vehicles", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--presets", nargs="+", default=["paper", "small"], choices=sorted(MODEL_PRESETS))
    parser.add_argument("--modes", type=int, default=1,
                        help="K forecast modes (the ONNX rows time the K-mode export: params, modes, mode_log_prob).")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    flags = cpu_flags()
    bf16 = has_bf16(flags)
    peak = fp32_peak(args.threads, flags)
    results = []
    # every PyTorch row first: with ONNX Runtime in the process (an export, live sessions) PyTorch ran
    # several times slower here, so its backends are timed before any ONNX Runtime one
    eager_ms: dict[str, float] = {}
    for preset in args.presets:
        results += one_pass_rows(preset, args, peak["fp32_peak_gmacs"], bf16, False, eager_ms)
        results += autoregressive_rows(preset, args.vehicles, args.repeats, args.modes)
    for preset in args.presets:
        results += one_pass_rows(preset, args, peak["fp32_peak_gmacs"], bf16, True, eager_ms)
    print(json.dumps({
        "benchmark": "inference", **machine(), "vehicles": args.vehicles, "threads": args.threads, "modes": args.modes,
        "fastest_one_pass": fastest(results),
        "repeats": args.repeats,
        "statistic": f"median ms of the repeats after warm-up, in {ROUNDS} rounds over the backends",
        "bf16": {"available": bf16, "units": sorted({"amx_bf16", "avx512_bf16"} & flags)
                 or "none: bf16 rows skipped"},
        "int8_units": sorted({"avx512_vnni", "avx_vnni", "amx_int8"} & flags),
        "peak": peak, "results": results,
    }, indent=2))


if __name__ == "__main__":
    main()
