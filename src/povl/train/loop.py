"""The training loop: NLL, Adam, seeded sampling, validation, best/last checkpoints, resume, DDP.

Every optimiser step ``i`` draws its batch from a generator seeded with ``(seed, i, rank)`` and
seeds dropout with ``(seed, i, rank)`` too, so a run resumed from its last checkpoint takes
exactly the steps an uninterrupted run takes. Distributed data-parallel training runs under
``torchrun`` (gloo on CPU, nccl on GPU): each process draws its own share of the batch.
"""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from povl.errors import PovlInputError
from povl.features import FeatureConfig, open_prepared
from povl.models import POVL, ModelConfig, TrainConfig, bivariate_nll, load_checkpoint, save_checkpoint
from povl.models.checkpoint import load_optimizer
from povl.train.data import SplitSamples

BEST, LAST = "best", "last"
SCALE_SAMPLES = 20_000


@dataclass
class TrainResult:
    """What a training run ends with."""

    out_dir: Path
    iterations: int
    best_val_rmse: float
    stopped_early: bool


def _dist_env() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return rank, world


def _target_scale(train: SplitSamples, seed: int, horizon: int) -> torch.Tensor:
    """Per-step RMS of the displacements ``(H, 2)`` [m] on a seeded subset of the training split."""
    batch, _ = train.batch(train.draw(np.random.default_rng([seed, 7]), min(SCALE_SAMPLES, len(train))))
    rms = np.sqrt(np.mean(batch.future.astype(np.float64) ** 2, axis=0))
    return torch.tensor(np.maximum(rms, 0.05), dtype=torch.float32)[:horizon]


def evaluate_split(model: POVL, samples: SplitSamples, indices: np.ndarray, chunk: int = 4096) -> dict[str, float]:
    """Mean NLL and displacement RMSE [m] (Frenet, over all steps) of ``model`` on ``indices``."""
    model.eval()
    nll_sum = se_sum = 0.0
    count = 0
    with torch.inference_mode():
        for i in range(0, len(indices), chunk):
            batch, _ = samples.batch(indices[i : i + chunk])
            params = model(torch.from_numpy(batch.observation), torch.from_numpy(batch.padding_mask))
            future = torch.from_numpy(batch.future)
            nll_sum += float(bivariate_nll(params, future).sum())
            se_sum += float(((params[..., :2] - future) ** 2).sum(-1).sum())
            count += future.shape[0] * future.shape[1]
    return {"nll": nll_sum / count, "rmse": float(np.sqrt(se_sum / count))}


def train(
    prepared_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    model_config: ModelConfig,
    train_config: TrainConfig,
    resume: bool = False,
    max_iterations: int | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train POVL on a prepared folder; write ``best/`` and ``last/`` checkpoints and logs to ``out_dir``.

    Args:
        max_iterations: stop after this many steps in this call (the schedule's own budget still
            applies); used to interrupt a run deliberately.
    """
    rank, world = _dist_env()
    distributed = world > 1
    if distributed and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if train_config.batch_size % world:
        raise PovlInputError(f"batch size {train_config.batch_size} is not divisible by {world} processes")
    out = Path(out_dir)
    manifest, recordings = open_prepared(prepared_dir)
    feature_config = FeatureConfig.from_json(manifest["config"])
    if model_config.horizon != feature_config.horizon or model_config.max_observation != feature_config.max_observation:
        raise PovlInputError("the model's horizon/observation window differ from the prepared samples'")
    train_samples = SplitSamples([r for r in recordings if r.split == "train"], feature_config,
                                 train_config.fixed_length)
    val_samples = SplitSamples([r for r in recordings if r.split == "val"], feature_config)
    if len(train_samples) == 0 or len(val_samples) == 0:
        raise PovlInputError(f"{prepared_dir}: training needs samples in both the train and the val split")
    val_indices = np.sort(np.random.default_rng([train_config.seed, 3]).choice(
        len(val_samples), min(train_config.val_samples, len(val_samples)), replace=False))

    torch.manual_seed(train_config.seed)
    model = POVL(model_config)
    norm = manifest["normalisation"]
    model.set_normalisation(torch.tensor(norm["mean"], dtype=torch.float32),
                            torch.tensor(norm["std"], dtype=torch.float32),
                            _target_scale(train_samples, train_config.seed, model_config.horizon))
    optimizer = torch.optim.Adam(model.parameters(), lr=train_config.learning_rate)
    state = {"iteration": 0, "best_val_rmse": float("inf"), "bad_validations": 0, "elapsed_s": 0.0}
    if resume and (out / LAST / "config.json").is_file():
        loaded, meta = load_checkpoint(out / LAST)
        model.load_state_dict(loaded.state_dict())
        load_optimizer(out / LAST, optimizer, meta)
        state.update(meta["train_state"])
    elif out.exists() and any(out.iterdir()) and not resume:
        raise PovlInputError(f"{out}: already holds a run (use --resume, or another --out)")
    out.mkdir(parents=True, exist_ok=True)
    net: torch.nn.Module = DistributedDataParallel(model) if distributed else model

    meta_base: dict[str, Any] = {
        "train": train_config.to_json(),
        "features": feature_config.to_json(),
        "data_config_hash": manifest["config_hash"],
        "data_recordings": {r["recording_id"]: r["key"] for r in manifest["recordings"]},
        "normalisation": norm,
        "target_scale": model.target_scale.tolist(),
    }
    log_path = out / "log.csv"
    writer = None
    if rank == 0:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tensorboard"))
        if state["iteration"] == 0 or not log_path.exists():
            with open(log_path, "w", newline="") as handle:
                csv.writer(handle).writerow(["iteration", "train_nll", "val_nll", "val_rmse", "elapsed_s"])
        (out / "run.json").write_text(json.dumps({**meta_base, "model": model_config.to_json()}, indent=2) + "\n")

    per_rank = train_config.batch_size // world
    end = train_config.max_iterations
    if max_iterations is not None:
        end = min(end, state["iteration"] + max_iterations)
    bar = tqdm(total=end, initial=state["iteration"], desc="train", unit="it", disable=not progress or rank != 0)
    running, running_n = 0.0, 0
    stopped_early = False
    start_clock = time.perf_counter() - state["elapsed_s"]
    while state["iteration"] < end:
        i = state["iteration"]
        net.train()
        rng = np.random.default_rng([train_config.seed, i, rank])
        batch, _ = train_samples.batch(train_samples.draw(rng, per_rank))
        torch.manual_seed(train_config.seed * 1_000_003 + i * 101 + rank)
        obs, mask = torch.from_numpy(batch.observation), torch.from_numpy(batch.padding_mask)
        future = torch.from_numpy(batch.future)
        params = net(obs, mask, future) if model_config.decoder == "autoregressive" else net(obs, mask)
        loss = bivariate_nll(params, future).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), train_config.grad_clip)
        optimizer.step()
        state["iteration"] = i + 1
        running += loss.item()
        running_n += 1
        bar.update()
        if state["iteration"] % train_config.val_every == 0 or state["iteration"] == end:
            state["elapsed_s"] = time.perf_counter() - start_clock
            if rank == 0:
                val = evaluate_split(model, val_samples, val_indices)
                improved = val["rmse"] < state["best_val_rmse"]
                if improved:
                    state["best_val_rmse"] = val["rmse"]
                    state["bad_validations"] = 0
                else:
                    state["bad_validations"] += 1
                meta = {**meta_base, "train_state": dict(state), "val": val}
                if improved:
                    save_checkpoint(out / BEST, model, meta)
                save_checkpoint(out / LAST, model, meta, optimizer)
                with open(log_path, "a", newline="") as handle:
                    csv.writer(handle).writerow([state["iteration"], running / max(running_n, 1), val["nll"],
                                                 val["rmse"], round(state["elapsed_s"], 1)])
                assert writer is not None
                writer.add_scalar("train/nll", running / max(running_n, 1), state["iteration"])
                writer.add_scalar("val/nll", val["nll"], state["iteration"])
                writer.add_scalar("val/rmse", val["rmse"], state["iteration"])
                writer.flush()
                bar.set_postfix(val_rmse=f"{val['rmse']:.3f}", best=f"{state['best_val_rmse']:.3f}")
            running, running_n = 0.0, 0
            stop = torch.tensor([state["bad_validations"] >= train_config.patience], dtype=torch.int32)
            if distributed:
                dist.broadcast(stop, src=0)
            if bool(stop.item()):
                stopped_early = True
                break
    bar.close()
    if writer is not None:
        writer.close()
    if distributed:
        dist.barrier()
    return TrainResult(out, state["iteration"], state["best_val_rmse"], stopped_early)
