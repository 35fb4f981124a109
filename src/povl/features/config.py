"""Configuration of the feature pipeline (validated once, hashed into the sample cache)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from povl.errors import PovlInputError

# version of the feature set: stored in every manifest and checkpoint; a checkpoint refuses a
# prepared folder of another version (1: the paper's 28 features; 2: + 10 existence flags)
FEATURE_VERSION = 2
N_PAPER_FEATURES = 28
N_SURROUNDING = 10
N_FEATURES = N_PAPER_FEATURES + N_SURROUNDING
SURROUNDING_NAMES: tuple[str, ...] = (
    "preceding", "following",
    "right_close_preceding", "right_close_following", "right_far_preceding", "right_far_following",
    "left_close_preceding", "left_close_following", "left_far_preceding", "left_far_following",
)
# names of the 38 input features, in order (units in FEATURE_UNITS): the paper's 28, then one
# existence flag per surrounding-vehicle slot (1: a real vehicle within the perception range,
# 0: a ghost)
FEATURE_NAMES: tuple[str, ...] = (
    "lateral_position_in_lane",
    "lateral_velocity",
    "longitudinal_velocity",
    "lateral_acceleration",
    "longitudinal_acceleration",
    *(f"{sv}_{axis}" for sv in SURROUNDING_NAMES for axis in ("ds", "dd")),
    "lane_width",
    "right_lane_type",
    "left_lane_type",
    *(f"{sv}_exists" for sv in SURROUNDING_NAMES),
)
# positions of the ego kinematics in a feature row
V_D, V_S = FEATURE_NAMES.index("lateral_velocity"), FEATURE_NAMES.index("longitudinal_velocity")
A_D, A_S = FEATURE_NAMES.index("lateral_acceleration"), FEATURE_NAMES.index("longitudinal_acceleration")
FEATURE_UNITS: tuple[str, ...] = ("m", "m/s", "m/s", "m/s^2", "m/s^2", *(["m"] * 20), "m", "type", "type",
                                  *(["flag"] * N_SURROUNDING))
# column of the first (ds) of each surrounding slot's (ds, dd) pair, and of its existence flag
SURROUNDING_COLUMNS: tuple[int, ...] = tuple(5 + 2 * k for k in range(N_SURROUNDING))
EXISTS_COLUMNS: tuple[int, ...] = tuple(N_PAPER_FEATURES + k for k in range(N_SURROUNDING))
# surrounding-vehicle slots: (lane offset from the target's lane, ahead?, rank in that direction)
SURROUNDING_SLOTS: tuple[tuple[int, bool, int], ...] = (
    (0, True, 0), (0, False, 0),
    (-1, True, 0), (-1, False, 0), (-1, True, 1), (-1, False, 1),
    (1, True, 0), (1, False, 0), (1, True, 1), (1, False, 1),
)


@dataclass(frozen=True)
class FeatureConfig:
    """Everything that decides the samples.

    Attributes:
        sample_rate_hz: rate of observations and predictions [Hz].
        min_observation: shortest observation [steps] (2 = 0.4 s at 5 Hz).
        max_observation: longest observation [steps]; shorter ones are zero-padded to this.
        horizon: predicted future steps (25 = 5 s at 5 Hz).
        perception_range_m: surrounding vehicles farther ahead/behind than this [m] are ghosts.
        ghost_ds_m: longitudinal offset [m] of a ghost: +this ahead, -this behind.
        ghost_dd_m: lateral offset [m] of a ghost: 0 in the own lane, -/+ this to the right/left.
        vehicle_classes: classes that are target and surrounding vehicles.
    """

    sample_rate_hz: float = 5.0
    min_observation: int = 2
    max_observation: int = 15
    horizon: int = 25
    perception_range_m: float = 150.0
    ghost_ds_m: float = 400.0
    ghost_dd_m: float = 3.5
    vehicle_classes: tuple[str, ...] = ("car", "van", "truck", "bus", "truck_bus")

    def __post_init__(self) -> None:
        if not 2 <= self.min_observation <= self.max_observation:
            raise PovlInputError("need 2 <= min_observation <= max_observation")
        if self.horizon < 1 or self.sample_rate_hz <= 0:
            raise PovlInputError("horizon and sample rate must be positive")
        if self.ghost_ds_m <= self.perception_range_m:
            raise PovlInputError("ghost vehicles must sit beyond the perception range")

    def frame_step(self, frame_rate: float) -> int:
        """Source frames per sample step; the recording's rate must be a multiple of the sample rate."""
        ratio = frame_rate / self.sample_rate_hz
        step = round(ratio)
        if step < 1 or abs(ratio - step) > 1e-6:
            raise PovlInputError(
                f"frame rate {frame_rate:g} Hz is not a multiple of the {self.sample_rate_hz:g} Hz sample rate"
            )
        return step

    def to_json(self) -> dict[str, object]:
        """Plain-JSON form."""
        out = asdict(self)
        out["vehicle_classes"] = list(self.vehicle_classes)
        return out

    @classmethod
    def from_json(cls, payload: dict[str, object]) -> FeatureConfig:
        """Inverse of :meth:`to_json` (as stored in a prepared folder's manifest)."""
        known = {f.name for f in fields(cls)}
        unknown = set(payload) - known
        if unknown:
            raise PovlInputError(f"unknown feature settings {sorted(unknown)}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in payload.items()}
        return cls(**values)  # type: ignore[arg-type]
