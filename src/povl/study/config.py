"""One planning study's settings, validated once; they make the key of its stored results."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from povl.closed_loop.collisions import FAULT_RULE_VERSION
from povl.closed_loop.idm_world import IDM_WORLD_VERSION
from povl.closed_loop.margins import MARGIN_MODES
from povl.closed_loop.params import ClosedLoopParams
from povl.errors import PovlInputError
from povl.plan.contingency import CONTINGENCY_VERSION
from povl.plan.mpc import PLANNER_VERSION, MPCParams, SafetyParams

WORLDS = ("replay", "sumo", "idm")
SENSITIVITY_LEVELS_M = (0.5, 1.0, 2.0)  # GT displaced by these [m] in the study's sensitivity check


@dataclass(frozen=True)
class StudyConfig:
    """What ``povl plan`` and the demo's planning stage run.

    Attributes:
        prepared_dir: the prepared samples (``povl prepare``) whose test recordings give the scenarios.
        checkpoint: the POVL checkpoint planned with beside GT and CV (``None``: none).
        fixed_checkpoint: a fixed-length (15-step) checkpoint planned with as ``FL``.
        start_offsets: ``None``: the merge-containing scenarios; else the paper's 5-s ones from each of
            these start steps (5 Hz) after a merging vehicle's first acceleration-lane step.
        max_scenarios: at most this many scenarios, spread evenly over all of them (``None``: all).
        noise_levels: GT displaced by Gaussian noise of each of these [m] (the sensitivity check).
        world: ``replay``, ``sumo`` (:mod:`povl.closed_loop.sumo_world`) or ``idm``
            (:mod:`povl.closed_loop.idm_world`); no ground truth in the reactive two.
        log_steps: write every scenario's per-step log; figures: draw the study's figures.
        params: the closed loop's and planner's settings.
        margins: ``scaled``: the constraints keep ``kappa sigma``; ``calibrated``: ``kappa q sigma`` with each
            forecaster's conformal quantile ``q`` fitted on the validation split
            (:mod:`povl.closed_loop.margins`), the field's σ-reach capped.
        self_check: also plan with GT displaced by POVL's and CV's error profiles (``GT~POVL``,
            ``GT~CV``, :mod:`povl.closed_loop.matched_noise`; replay only) and rank them.
        modes_checkpoint: a K-mode checkpoint planned with twice: ``POVL-K`` (its moment-matched
            forecast, the single-plan planner) and ``POVL-KC`` (its modes, the contingency planner).
        recently_observed_only: run only the scenarios (of those ``max_scenarios`` picks) of the
            recently-observed stratum (:mod:`povl.closed_loop.recency`: decided from the recording and
            the perception alone), so that a slow world can give the stratum its power without running
            the rest.
    """

    prepared_dir: Path
    checkpoint: Path | None = None
    fixed_checkpoint: Path | None = None
    start_offsets: tuple[int, ...] | None = None
    max_scenarios: int | None = None
    noise_levels: tuple[float, ...] = ()
    world: str = "replay"
    log_steps: bool = False
    figures: bool = True
    params: ClosedLoopParams = field(default_factory=ClosedLoopParams)
    margins: str = "scaled"
    self_check: bool = False
    recently_observed_only: bool = False
    modes_checkpoint: Path | None = None

    def __post_init__(self) -> None:
        if self.world not in WORLDS:
            raise PovlInputError(f"unknown world {self.world!r}: one of {', '.join(WORLDS)}")
        if self.margins not in MARGIN_MODES:
            raise PovlInputError(f"unknown margins {self.margins!r}: one of {', '.join(MARGIN_MODES)}")
        if self.world != "replay" and (self.noise_levels or self.self_check):
            raise PovlInputError("the sensitivity check and the self-check need ground truth, which only the "
                                 "replay world has")
        if self.max_scenarios is not None and self.max_scenarios < 1:
            raise PovlInputError(f"max_scenarios must be at least 1, got {self.max_scenarios}")
        if self.start_offsets is not None and any(offset < 0 for offset in self.start_offsets):
            raise PovlInputError("start offsets must not be negative")

    @property
    def scenario_kind(self) -> str:
        """``merge`` or ``paper``."""
        return "merge" if self.start_offsets is None else "paper"

    def check_checkpoints(self, manifest: dict[str, Any]) -> None:
        """Load each checkpoint once here, so that a corrupt or mismatched one fails in one line, not in
        a worker."""
        from povl.models import load_checkpoint, require_matching_features

        for folder in (self.checkpoint, self.fixed_checkpoint, self.modes_checkpoint):
            if folder is not None:
                if not (Path(folder) / "config.json").is_file():
                    raise PovlInputError(f"{folder}: not a checkpoint folder (no config.json)")
                _, meta = load_checkpoint(folder)
                require_matching_features(meta, manifest, folder)

    def store_settings(self, manifest: dict[str, Any]) -> dict[str, Any]:
        """The settings a stored scenario result is valid for (hashed into the store key; keys kept as
        they were when the results were first stored, so that older study folders resume)."""
        stored_params = asdict(self.params)
        if not self.params.occlusion:  # results stored before the occlusion model existed stay valid
            stored_params.pop("occlusion")
        return {
            "params": stored_params, "checkpoint": str(self.checkpoint), "fixed": str(self.fixed_checkpoint),
            "noise": list(self.noise_levels),
            "offsets": None if self.start_offsets is None else list(self.start_offsets),
            "planner": PLANNER_VERSION, "fault_rule": FAULT_RULE_VERSION,
            "data": [r["key"] for r in manifest["recordings"]],
            **({"world": self.world} if self.world != "replay" else {}),  # replay results predate worlds
            **({"idm_world": IDM_WORLD_VERSION} if self.world == "idm" else {}),
            **({"margins": self.margins} if self.margins != "scaled" else {}),
            **({"self_check": True} if self.self_check else {}),
            **({"modes": str(self.modes_checkpoint)} if self.modes_checkpoint is not None else {}),
            **({"contingency": CONTINGENCY_VERSION} if self.modes_checkpoint is not None and CONTINGENCY_VERSION > 1
               else {}),
        }

    def to_json(self) -> dict[str, Any]:
        """The settings as JSON (written beside the study's outputs)."""
        out = asdict(self)
        for name in ("prepared_dir", "checkpoint", "fixed_checkpoint", "modes_checkpoint"):
            out[name] = None if out[name] is None else str(out[name])
        out["start_offsets"] = None if self.start_offsets is None else list(self.start_offsets)
        out["noise_levels"] = list(self.noise_levels)
        return out


def parse_start_offsets(text: str) -> tuple[int, ...]:
    """Start offsets (5-Hz steps) from comma-separated integers, e.g. ``"0,5,10"``."""
    try:
        offsets = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise PovlInputError(f"--start-offsets expects comma-separated integers, got {text!r}") from None
    if any(v < 0 for v in offsets):
        raise PovlInputError("--start-offsets must not be negative")
    return offsets


def planner_settings(mode: str = "safe", solver: str = "ipopt", sigma_factor: float = 1.0,
                     occlusion: bool = False, perception_range: float = 150.0,
                     choose_gap: bool = True) -> ClosedLoopParams:
    """The closed loop's settings for ``povl plan``'s options (the rest at their defaults); ``choose_gap``
    off leaves the merge decision to the fixed acceptance rule alone."""
    params = ClosedLoopParams(mpc=MPCParams(mode=mode, solver=solver, safety=SafetyParams(sigma_factor=sigma_factor)),
                              occlusion=occlusion, perception_range=perception_range)
    return params if choose_gap else replace(params, gap=replace(params.gap, choose_gap=False))
