"""The training loop: NLL, Adam with warm-up and cosine decay, seeded sampling, validation,
best/last checkpoints, resume, DDP.

The best checkpoint is the one with the lowest validation cumulative Cartesian RMSE to 5 s; it is
saved with the per-step sigma calibration fitted on the validation split at that point
(:func:`povl.train.validation.validate`), and its evidence guard is fitted when training ends
(:func:`povl.train.guard.fit_guard`). ``last/`` keeps the uncalibrated model and Adam's
state for ``--resume``.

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
from povl.features.cache import check_source
from povl.features.split_samples import SplitSamples
from povl.models import POVL, ModelConfig, TrainConfig, bivariate_nll, load_checkpoint, save_checkpoint
from povl.models.checkpoint import GUARD_PREFIX, load_optimizer, require_matching_features
from povl.models.mixture import mode_loss
from povl.train.guard import fit_guard
from povl.train.validation import ValidationSet, validate

BEST, LAST = "best", "last"
SCALE_SAMPLES = 20_000


@dataclass
class TrainResult:
    """What a training run ends with (``best_val_rmse``: cumulative Cartesian RMSE to 5 s [m])."""

    out_dir: Path
    iterations: int
    best_val_rmse: float
    stopped_early: bool


@dataclass(frozen=True)
class InitFrom:
    """Fine-tuning: start from a trained checkpoint's weights instead of a fresh initialisation.

    Attributes:
        checkpoint: the checkpoint folder (its architecture is used; its calibration and guard are
            not: both are fitted anew on the new data).
        refit_normalisation: standardise the features and scale the residual with the new training
            split's statistics instead of the checkpoint's.
        freeze_encoder: train the decoder and head only (input projection and encoder fixed).
    """

    checkpoint: Path
    refit_normalisation: bool = False
    freeze_encoder: bool = False

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return {"checkpoint": str(self.checkpoint), "refit_normalisation": self.refit_normalisation,
                "freeze_encoder": self.freeze_encoder}


def _initial_weights(model: POVL, init: InitFrom, manifest: dict[str, Any]) -> None:
    """Copy ``init.checkpoint``'s weights into ``model`` (normalisation too unless refitted) and
    freeze its encoder if asked."""
    source, meta = load_checkpoint(init.checkpoint)
    require_matching_features(meta, manifest, init.checkpoint)
    if source.config != model.config:
        raise PovlInputError(f"{init.checkpoint}: its architecture differs from the model to train")
    state = {k: v for k, v in source.state_dict().items() if not k.startswith(GUARD_PREFIX)
             and k not in ("sigma_calibration", "sigma_floor")}
    if init.refit_normalisation:
        state = {k: v for k, v in state.items() if k not in ("feature_mean", "feature_std", "target_scale")}
    model.load_state_dict(state, strict=False)
    if init.freeze_encoder:
        model.input_projection.requires_grad_(False)
        model.encoder.requires_grad_(False)


class _ModeOutputs(torch.nn.Module):
    """``model.forward_modes`` as a module's forward, so that data-parallel training wraps it."""

    def __init__(self, model: POVL) -> None:
        super().__init__()
        self.model = model

    def forward(self, observation: torch.Tensor, padding_mask: torch.Tensor, future: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model.forward_modes(observation, padding_mask, future)


def _dist_env() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return rank, world


def _target_scale(model: POVL, train: SplitSamples, seed: int) -> torch.Tensor:
    """Per-step RMS ``(H, 2)`` [m] of what the head regresses (the residual over the model's prior)
    on a seeded subset of the training split."""
    batch, _ = train.batch(train.draw(np.random.default_rng([seed, 7]), min(SCALE_SAMPLES, len(train))))
    with torch.no_grad():
        prior = model.prior(torch.from_numpy(batch.observation)).double().numpy()
    rms = np.sqrt(np.mean((batch.future.astype(np.float64) - prior) ** 2, axis=0))
    return torch.tensor(np.maximum(rms, 0.01), dtype=torch.float32)


def _guard_best(folder: Path, train_samples: SplitSamples, val_samples: SplitSamples, seed: int) -> None:
    """Fit the evidence guard of the best checkpoint (once: a best checkpoint written since has none)."""
    best, meta = load_checkpoint(folder)
    if best.guard.active:
        return
    report = fit_guard(best, train_samples, val_samples, seed=seed)
    meta = {key: value for key, value in meta.items() if key not in ("feature_version", "model")}
    save_checkpoint(folder, best, {**meta, "guard": report})


def train(
    prepared_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    model_config: ModelConfig,
    train_config: TrainConfig,
    resume: bool = False,
    max_iterations: int | None = None,
    progress: bool = True,
    init: InitFrom | None = None,
) -> TrainResult:
    """Train POVL on a prepared folder; write ``best/`` and ``last/`` checkpoints and logs to ``out_dir``.

    Args:
        max_iterations: stop after this many steps in this call (the schedule's own budget still
            applies); used to interrupt a run deliberately.
        init: fine-tune from a trained checkpoint (``model_config`` must be its architecture).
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
    val_records = [(record, r) for record, r in zip(manifest["recordings"], recordings, strict=True)
                   if r.split == "val"]
    val_samples = SplitSamples([r for _, r in val_records], feature_config)
    if len(train_samples) == 0 or len(val_samples) == 0:
        raise PovlInputError(f"{prepared_dir}: training needs samples in both the train and the val split")
    if abs(model_config.step_s * feature_config.sample_rate_hz - 1.0) > 1e-9:
        raise PovlInputError(f"the model's step of {model_config.step_s} s differs from the samples' "
                             f"{1.0 / feature_config.sample_rate_hz} s")
    val_indices = np.sort(np.random.default_rng([train_config.seed, 3]).choice(
        len(val_samples), min(train_config.val_samples, len(val_samples)), replace=False))
    val_set = ValidationSet.build(val_samples, [check_source(record) for record, _ in val_records], val_indices) \
        if rank == 0 else None

    torch.manual_seed(train_config.seed)
    model = POVL(model_config)
    norm = manifest["normalisation"]
    stats = ("mean", "std") if model_config.existence_flags else ("mean_with_ghosts", "std_with_ghosts")
    model.set_normalisation(torch.tensor(norm[stats[0]], dtype=torch.float32),
                            torch.tensor(norm[stats[1]], dtype=torch.float32), torch.ones(model_config.horizon, 2))
    model.target_scale.copy_(_target_scale(model, train_samples, train_config.seed))
    if init is not None:
        _initial_weights(model, init, manifest)
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(trainable, lr=train_config.learning_rate_at(0))
    state = {"iteration": 0, "best_val_rmse": float("inf"), "bad_validations": 0, "elapsed_s": 0.0}
    if resume and (out / LAST / "config.json").is_file():
        loaded, meta = load_checkpoint(out / LAST)
        model.load_state_dict(loaded.state_dict())
        load_optimizer(out / LAST, optimizer, meta)
        state.update(meta["train_state"])
    elif out.exists() and any(out.iterdir()) and not resume:
        raise PovlInputError(f"{out}: already holds a run (use --resume, or another --out)")
    out.mkdir(parents=True, exist_ok=True)
    trained: torch.nn.Module = model if model_config.modes == 1 else _ModeOutputs(model)
    net: torch.nn.Module = DistributedDataParallel(trained) if distributed else trained

    meta_base: dict[str, Any] = {
        "train": train_config.to_json(),
        "features": feature_config.to_json(),
        "data_config_hash": manifest["config_hash"],
        "data_recordings": {r["recording_id"]: r["key"] for r in manifest["recordings"]},
        "data_splits": {r["recording_id"]: r["split"] for r in manifest["recordings"]},
        "selection": "lowest validation cumulative Cartesian RMSE to 5 s",
        "normalisation": norm,
        "target_scale": model.target_scale.tolist(),
    }
    if init is not None:
        meta_base["init_from"] = init.to_json()
        if not init.refit_normalisation:
            meta_base["normalisation"] = {"from_checkpoint": str(init.checkpoint)}
    log_path = out / "log.csv"
    writer = None
    if rank == 0:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tensorboard"))
        if state["iteration"] == 0 or not log_path.exists():
            with open(log_path, "w", newline="") as handle:
                csv.writer(handle).writerow(["iteration", "learning_rate", "train_nll", "val_nll", "val_rmse_frenet",
                                             "val_rmse_1s", "val_rmse", "elapsed_s"])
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
        learning_rate = train_config.learning_rate_at(i)
        for group in optimizer.param_groups:
            group["lr"] = learning_rate
        teacher = future if model_config.decoder == "autoregressive" else None
        if model_config.modes == 1:
            loss = bivariate_nll(net(obs, mask, teacher), future).mean()
        else:
            modes, log_prob = net(obs, mask, teacher)
            loss = mode_loss(train_config.mode_loss, modes, log_prob, future).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trainable, train_config.grad_clip)
        optimizer.step()
        state["iteration"] = i + 1
        running += loss.item()
        running_n += 1
        bar.update()
        if state["iteration"] % train_config.val_every == 0 or state["iteration"] == end:
            state["elapsed_s"] = time.perf_counter() - start_clock
            if rank == 0:
                assert val_set is not None and writer is not None
                validation = validate(model, val_set)
                val: dict[str, Any] = dict(validation.metrics)
                improved = val["rmse_5s"] < state["best_val_rmse"]
                if improved:
                    state["best_val_rmse"] = val["rmse_5s"]
                    state["bad_validations"] = 0
                else:
                    state["bad_validations"] += 1
                if improved:
                    factor, floor = validation.calibration()
                    val.update(sigma_calibration=factor.tolist(), sigma_floor=floor.tolist())
                    model.sigma_calibration.copy_(torch.from_numpy(factor))
                    model.sigma_floor.copy_(torch.from_numpy(floor))
                    save_checkpoint(out / BEST, model, {**meta_base, "train_state": dict(state), "val": val})
                    model.reset_calibration()
                meta = {**meta_base, "train_state": dict(state), "val": val}
                save_checkpoint(out / LAST, model, meta, optimizer)
                train_nll = running / max(running_n, 1)
                with open(log_path, "a", newline="") as handle:
                    csv.writer(handle).writerow([state["iteration"], f"{learning_rate:.3g}", train_nll, val["nll"],
                                                 val["rmse_frenet"], val["rmse_1s"], val["rmse_5s"],
                                                 round(state["elapsed_s"], 1)])
                writer.add_scalar("train/nll", train_nll, state["iteration"])
                writer.add_scalar("train/learning_rate", learning_rate, state["iteration"])
                for key in ("nll", "rmse_frenet", "rmse_1s", "rmse_5s"):
                    writer.add_scalar(f"val/{key}", val[key], state["iteration"])
                writer.flush()
                bar.set_postfix(val_5s=f"{val['rmse_5s']:.3f}", best=f"{state['best_val_rmse']:.3f}")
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
    if rank == 0 and (out / BEST / "config.json").is_file():
        _guard_best(out / BEST, train_samples, val_samples, train_config.seed)
    if distributed:
        dist.barrier()
    return TrainResult(out, state["iteration"], state["best_val_rmse"], stopped_early)
