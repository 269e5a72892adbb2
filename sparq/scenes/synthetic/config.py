"""Typed, validated settings of the synthetic world, built from ``conf/generator/synthetic.yaml``.

The YAML (or the keyword arguments Hydra passes to :class:`~sparq.scenes.synthetic.SyntheticSource`)
is turned once by :func:`sparq.config.read_config` into frozen dataclasses of plain Python
numbers, so the hot path never touches OmegaConf. Bounds are declared on the fields; every error
is a :class:`sparq.config.ConfigError` naming the full key (``generator.road.lane_width``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from omegaconf import DictConfig

from sparq.config import (
    Bounds, NonNegative, NonNegativeInt, Positive, PositiveInt, Probability, read_config,
    read_value, require, setting,
)

FAMILIES = ("straight", "curved", "intersection4", "intersection_t", "merge")
CONFIG_PATH = "generator"  # where the entry points compose this config


# ---- small value types ------------------------------------------------------------------------
@dataclass(frozen=True)
class Range:
    """A closed interval ``[lo, hi]`` sampled uniformly (``[min, max]`` in the YAML)."""

    lo: float
    hi: float

    @classmethod
    def from_config(cls, v: Any, key: str, bounds: Bounds) -> Range:
        require(isinstance(v, (list, tuple)) and len(v) == 2, key, f"expected [min, max], got {v!r}")
        lo, hi = (read_value(float, x, f"{key}.{n}", bounds) for x, n in zip(v, ("min", "max")))
        require(lo <= hi, key, f"min {lo} > max {hi}")
        return cls(lo, hi)

    def sample(self, rng: np.random.Generator, size: int | None = None) -> Any:
        if size is None:
            return self.lo + (self.hi - self.lo) * rng.random()
        return rng.uniform(self.lo, self.hi, size)

    def sample_int(self, rng: np.random.Generator) -> int:
        return int(rng.integers(int(self.lo), int(self.hi) + 1))


@dataclass(frozen=True)
class Normal:
    """A clipped normal distribution ``{mean, std, min, max}`` (min and max > 0)."""

    mean: float
    std: NonNegative[float]
    lo: float = setting(gt=0.0, key="min")
    hi: float = setting(gt=0.0, key="max")

    def __post_init__(self) -> None:
        require(self.lo <= self.hi, "min", f"min {self.lo} > max {self.hi}")

    def sample(self, rng: np.random.Generator, size: int | None = None) -> Any:
        if size is None:
            return min(max(self.mean + self.std * rng.standard_normal(), self.lo), self.hi)
        return np.clip(rng.normal(self.mean, self.std, size), self.lo, self.hi)


def pick(rng: np.random.Generator, weights: list[float]) -> int:
    """Index drawn with probability proportional to ``weights`` (cheaper than ``rng.choice``)."""
    total = sum(weights)
    r = rng.random() * total
    acc = 0.0
    for i, wt in enumerate(weights):
        acc += wt
        if r < acc:
            return i
    return max(i for i, wt in enumerate(weights) if wt > 0)


# ---- sections ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class RoadConfig:
    lanes_per_direction: tuple[int, ...] = setting(ge=1, le=6)  # zero lanes is not a road
    lanes_per_direction_weights: NonNegative[tuple[float, ...]]
    lane_width: Range = setting(ge=2.0, le=6.0)
    oncoming_prob: Probability
    oncoming_same_lanes_prob: Probability
    urban_speed_limit: Positive[float]
    sidewalk_offset: Range = setting(ge=0.5)

    def __post_init__(self) -> None:
        n, w = self.lanes_per_direction, self.lanes_per_direction_weights
        require(len(n) > 0, "lanes_per_direction", "expected a non-empty list of lane counts")
        require(len(w) == len(n), "lanes_per_direction_weights",
                f"expected one weight per entry of road.lanes_per_direction ({len(n)}), got {list(w)}")
        require(sum(w) > 0, "lanes_per_direction_weights", "weights must not all be zero")


@dataclass(frozen=True)
class StraightConfig:
    speed_limit: Range = setting(gt=0.0, le=40.0)
    length: Range = setting(ge=100.0)
    crosswalk_prob: Probability
    crosswalk_position: Range = setting(ge=0.05, le=0.95)
    crosswalk_width: Range = setting(gt=0.5)
    stop_line_gap: NonNegative[float]


@dataclass(frozen=True)
class CurvedConfig:
    speed_limit: Range = setting(gt=0.0, le=40.0)
    radius: Range = setting(ge=20.0)
    turn_angle_deg: Range = setting(ge=0.0, le=180.0)
    left_prob: Probability
    max_arc_length: Positive[float]
    lead_in: Range = setting(ge=10.0)
    lead_out: float = setting(ge=100.0)
    max_lateral_acc: Positive[float]


@dataclass(frozen=True)
class TurnWeights:
    """Relative weights of the movements through an intersection."""

    straight: NonNegative[float]
    left: NonNegative[float]
    right: NonNegative[float]

    def __post_init__(self) -> None:
        require(self.straight + self.left + self.right > 0, "straight", "weights must not all be zero")


@dataclass(frozen=True)
class IntersectionConfig:
    speed_limit: Range = setting(gt=0.0, le=40.0)
    arm_length: Range = setting(ge=80.0)
    box_margin: NonNegative[Range]
    crosswalk_prob: Probability
    crosswalk_width: Range = setting(gt=0.5)
    crosswalk_gap: NonNegative[float]
    stop_line_gap: NonNegative[float]
    turn_weights: TurnWeights


@dataclass(frozen=True)
class MergeConfig:
    speed_limit: Range = setting(gt=0.0, le=40.0)
    length: Range = setting(ge=150.0)
    merge_position: Positive[Range]
    ramp_offset: Range = setting(ge=5.0)
    ramp_length: Range = setting(ge=20.0)
    ramp_lead_in: float = setting(ge=10.0)
    ramp_ego_prob: Probability
    ego_merge_clearance: NonNegative[float]
    ego_ramp_end_clearance: NonNegative[float]

    def __post_init__(self) -> None:
        require(self.merge_position.hi < self.length.lo - 100.0, "merge_position",
                "must leave at least 100 m of main road after the merge")


@dataclass(frozen=True)
class SignalConfig:
    green_s: Positive[Range]
    yellow_s: NonNegative[float]
    all_red_s: NonNegative[float]
    pedestrian_phase_s: Positive[Range]
    red_start_prob: Probability


@dataclass(frozen=True)
class VehicleClass:
    weight: NonNegative[float]
    length: Normal
    width: Normal
    max_accel: Positive[Range]


@dataclass(frozen=True)
class VehicleConfig:
    classes: dict[str, VehicleClass]  # by name, in the YAML's order
    density_per_100m: NonNegative[Range]
    spawn_gap: Positive[Range]
    spawn_end_margin: NonNegative[float]
    speed_factor: Normal
    slow_prob: Probability
    slow_factor: Range = setting(gt=0.0, le=1.0)
    lane_change_prob: Probability
    lane_change_duration_s: Range = setting(ge=0.5)
    lane_change_start: NonNegative[Range]
    lane_change_min_speed: NonNegative[float]
    lane_change_min_distance: float = setting(ge=1.0)
    lane_change_clearance: NonNegative[float]
    double_parked_prob: Probability
    double_parked_ego_lane_prob: Probability
    double_parked_ahead: Positive[Range]
    double_parked_position: Range = setting(ge=0.0, le=1.0)
    double_parked_lateral: NonNegative[Range]
    double_parked_end_clearance: NonNegative[float]
    double_parked_gap: NonNegative[float]
    curb_parked_per_100m: NonNegative[Range]
    curb_gap: NonNegative[float]
    curb_parked_max_length: Positive[float]
    curb_parked_spacing: NonNegative[float]
    kerb_clearance: NonNegative[Range]
    crossing_clearance: NonNegative[float]

    def __post_init__(self) -> None:
        require(len(self.classes) > 0, "classes", "expected a non-empty mapping")
        require(sum(c.weight for c in self.classes.values()) > 0, "classes", "class weights must not all be zero")


@dataclass(frozen=True)
class IDMConfig:
    comfort_decel: Positive[float]
    max_decel: Positive[float]
    min_gap: Positive[float]
    time_headway: Positive[Range]
    exponent: Positive[float]
    yellow_decel: Positive[float]
    curve_lateral_acc: Positive[float]
    stop_buffer: NonNegative[float]
    stop_overshoot: NonNegative[float]
    initial_speed_passes: NonNegativeInt

    def __post_init__(self) -> None:
        require(self.max_decel >= self.comfort_decel, "max_decel", "must be >= idm.comfort_decel")


@dataclass(frozen=True)
class CyclistConfig:
    prob: Probability
    count: NonNegative[Range]
    speed: Positive[Range]
    edge_clearance: NonNegative[float]
    end_clearance: NonNegative[float]
    spawn_gap: NonNegative[float]
    max_accel: Positive[float]
    time_headway: Positive[float]
    length: Normal
    width: Normal


@dataclass(frozen=True)
class PedestrianConfig:
    sidewalk_per_100m: NonNegative[Range]
    speed: Positive[Range]
    standing_prob: Probability
    crossing_prob: Probability
    crossing_count: Range = setting(ge=1.0)
    waiting_prob: Probability
    jaywalk_prob: Probability
    crossing_progress: Range
    yield_lateral: NonNegative[float]
    yield_lookahead_s: NonNegative[float]
    forward_prob: Probability
    crossing_lateral: Probability
    waiting_position: NonNegative[Range]
    jaywalk_position: Range = setting(ge=0.0, le=1.0)
    jaywalk_half_width: Positive[float]
    corner_radius: NonNegative[float]
    length: Normal
    width: Normal


@dataclass(frozen=True)
class StaticConfig:
    prob: Probability
    count: NonNegative[Range]
    size: Positive[Range]
    lane_intrusion: NonNegative[Range]
    spacing: NonNegative[float]
    clearance: NonNegative[Range]


@dataclass(frozen=True)
class EgoConfig:
    length: float = setting(ge=0.5, le=20.0)
    width: float = setting(ge=0.5, le=5.0)
    speed_factor: Normal
    leader_prob: Probability
    leader_gap: NonNegative[Range]
    leader_headway: NonNegative[Range]
    follower_prob: Probability
    follower_gap: NonNegative[Range]
    start_s: NonNegative[Range]
    intersection_distance: NonNegative[Range]
    route_accel: NonNegative[float]
    route_margin: NonNegative[float]
    crawl_speed: NonNegative[float]
    crawl_keep_prob: Probability
    max_redraws: NonNegativeInt


@dataclass(frozen=True)
class SyntheticConfig:
    """All settings of :class:`~sparq.scenes.synthetic.SyntheticSource` (one section per YAML key)."""

    dt: float = setting(gt=0.0, le=1.0)
    history: int = setting(ge=2)
    horizon: PositiveInt
    warmup_s: NonNegative[float]
    warmup_dt: float = setting(gt=0.0, le=0.5)
    history_substeps: PositiveInt
    agent_radius: Positive[float]
    spawn_margin: NonNegative[float]
    spawn_lookahead: Probability
    path_extension: float = setting(ge=1.0)
    overlap_margin: NonNegative[float]
    world_offset: float = setting(ge=0.0, le=1e5)
    lane_spacing: float = setting(ge=0.05, le=1.0)
    connector_spacing: float = setting(ge=0.05, le=1.0)
    line_spacing: float = setting(ge=0.05)
    families: NonNegative[dict[str, float]]  # map family -> weight
    road: RoadConfig
    straight: StraightConfig
    curved: CurvedConfig
    intersection: IntersectionConfig
    merge: MergeConfig
    signals: SignalConfig
    vehicles: VehicleConfig
    idm: IDMConfig
    cyclists: CyclistConfig
    pedestrians: PedestrianConfig
    static: StaticConfig
    ego: EgoConfig

    def __post_init__(self) -> None:
        require(len(self.families) > 0, "families", "needs at least one family with a weight")
        for name in self.families:
            require(name in FAMILIES, f"families.{name}", f"unknown family (known: {', '.join(FAMILIES)})")
        require(sum(self.families.values()) > 0, "families", "weights must not all be zero")

    @property
    def family_names(self) -> tuple[str, ...]:
        return tuple(self.families)

    @property
    def family_weights(self) -> tuple[float, ...]:
        return tuple(self.families.values())

    @property
    def warmup_steps(self) -> int:
        """Coarse warm-up steps of ``warmup_dt`` before the fine (``dt``) history window."""
        return int(round(self.warmup_s / self.warmup_dt))

    @property
    def history_macro_steps(self) -> int:
        """IDM steps of ``history_substeps * dt`` covering the ``history + 2`` fine states (the
        state before the first history step, the history, and one step after t0)."""
        return -(-(self.history + 1) // self.history_substeps)

    def step_lengths(self) -> np.ndarray:
        """Lengths (s) of the simulated IDM steps: the warm-up, then the history macro steps."""
        return np.concatenate([np.full(self.warmup_steps, self.warmup_dt),
                               np.full(self.history_macro_steps, self.history_substeps * self.dt)])

    @property
    def t0(self) -> float:
        """Simulation time of the scene's current time t0."""
        return self.warmup_steps * self.warmup_dt + self.history * self.dt

    @staticmethod
    def from_mapping(cfg: Mapping | DictConfig) -> SyntheticConfig:
        """Validate ``cfg`` (the YAML's keys, ``_target_`` ignored) into a :class:`SyntheticConfig`."""
        return read_config(SyntheticConfig, cfg, CONFIG_PATH)
