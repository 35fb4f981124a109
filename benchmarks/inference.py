"""POVL inference time for the 64 target vehicles of one scene (prints JSON).

For each preset (paper, small) and decoder (one-pass, autoregressive with its key/value cache):
plain eager forward (autograd on) and ``torch.inference_mode`` (no autograd, PyTorch's fused
transformer fast path), with the largest deviation of the predicted means from the eager output.
(``torch.ao`` int8 dynamic quantisation is deprecated in torch 2.13 and its quantised linear layers
break the transformer layers' fast path, so it is not offered.) Untrained weights: timing does not
depend on their values. Median of ``--repeats`` runs after a warm-up.

Usage: python benchmarks/inference.py [--vehicles 64] [--repeats 20]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from machine import machine
from povl.features import EXISTS_COLUMNS, N_FEATURES
from povl.models import MODEL_PRESETS, POVL, ModelConfig


def _time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)) * 1000.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--vehicles", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    torch.manual_seed(0)
    obs = torch.randn(args.vehicles, 15, N_FEATURES)
    obs[..., list(EXISTS_COLUMNS)] = 1.0  # every surrounding slot holds a real vehicle
    lengths = torch.randint(2, 16, (args.vehicles,))
    mask = torch.arange(15)[None, :] < (15 - lengths)[:, None]
    results = []
    for preset in ("paper", "small"):
        for decoder in ("one_pass", "autoregressive"):
            config = ModelConfig(**{**MODEL_PRESETS[preset].to_json(), "decoder": decoder})
            model = POVL(config).eval()
            repeats = args.repeats if decoder == "one_pass" else max(3, args.repeats // 5)
            with torch.no_grad():
                reference = model(obs, mask)
            eager_ms = _time(lambda m=model: m(obs, mask), repeats)

            def inference(m=model):
                with torch.inference_mode():
                    return m(obs, mask)

            inference_ms = _time(inference, repeats)
            with torch.inference_mode():
                deviation_i = float((inference() - reference)[..., :2].abs().max())
            results.append({
                "preset": preset, "decoder": decoder,
                "parameters": sum(p.numel() for p in model.parameters()),
                "eager_ms": round(eager_ms, 1),
                "inference_mode_ms": round(inference_ms, 1),
                "inference_mode_max_mean_deviation_m": deviation_i,
            })
    print(json.dumps({"benchmark": "inference", **machine(), "vehicles": args.vehicles,
                      "threads": torch.get_num_threads(), "results": results}, indent=2))


if __name__ == "__main__":
    main()
