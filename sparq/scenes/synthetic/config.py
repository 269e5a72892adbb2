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

from sparq.config import Bounds, probability, read_config, read_value, require, setting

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
    std: float = setting(ge=0.0)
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
    lanes_per_direction_weights: tuple[float, ...] = setting(ge=0.0)
    lane_width: Range = setting(ge=2.0, le=6.0)
    oncoming_prob: float = probability()
    oncoming_same_lanes_prob: float = probability()
    urban_speed_limit: float = setting(gt=0.0)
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
    crosswalk_prob: float = probability()
    crosswalk_position: Range = setting(ge=0.05, le=0.95)
    crosswalk_width: Range = setting(gt=0.5)
    stop_line_gap: float = setting(ge=0.0)


@dataclass(frozen=True)
class CurvedConfig:
    speed_limit: Range = setting(gt=0.0, le=40.0)
    radius: Range = setting(ge=20.0)
    turn_angle_deg: Range = setting(ge=0.0, le=180.0)
    left_prob: float = probability()
    max_arc_length: float = setting(gt=0.0)
    lead_in: Range = setting(ge=10.0)
    lead_out: float = setting(ge=100.0)
    max_lateral_acc: float = setting(gt=0.0)


@dataclass(frozen=True)
class TurnWeights:
    """Relative weights of the movements through an intersection."""

    straight: float = setting(ge=0.0)
    left: float = setting(ge=0.0)
    right: float = setting(ge=0.0)

    def __post_init__(self) -> None:
        require(self.straight + self.left + self.right > 0, "straight", "weights must not all be zero")


@dataclass(frozen=True)
class IntersectionConfig:
    speed_limit: Range = setting(gt=0.0, le=40.0)
    arm_length: Range = setting(ge=80.0)
    box_margin: Range = setting(ge=0.0)
    crosswalk_prob: float = probability()
    crosswalk_width: Range = setting(gt=0.5)
    crosswalk_gap: float = setting(ge=0.0)
    stop_line_gap: float = setting(ge=0.0)
    turn_weights: TurnWeights = setting()


@dataclass(frozen=True)
class MergeConfig:
    speed_limit: Range = setting(gt=0.0, le=40.0)
    length: Range = setting(ge=150.0)
    merge_position: Range = setting(gt=0.0)
    ramp_offset: Range = setting(ge=5.0)
    ramp_length: Range = setting(ge=20.0)
    ramp_lead_in: float = setting(ge=10.0)
    ramp_ego_prob: float = probability()
    ego_merge_clearance: float = setting(ge=0.0)
    ego_ramp_end_clearance: float = setting(ge=0.0)

    def __post_init__(self) -> None:
        require(self.merge_position.hi < self.length.lo - 100.0, "merge_position",
                "must leave at least 100 m of main road after the merge")


@dataclass(frozen=True)
class SignalConfig:
    green_s: Range = setting(gt=0.0)
    yellow_s: float = setting(ge=0.0)
    all_red_s: float = setting(ge=0.0)
    pedestrian_phase_s: Range = setting(gt=0.0)
    red_start_prob: float = probability()


@dataclass(frozen=True)
class VehicleClass:
    weight: float = setting(ge=0.0)
    length: Normal = setting()
    width: Normal = setting()
    max_accel: Range = setting(gt=0.0)


@dataclass(frozen=True)
class VehicleConfig:
    classes: dict[str, VehicleClass]  # by name, in the YAML's order
    density_per_100m: Range = setting(ge=0.0)
    spawn_gap: Range = setting(gt=0.0)
    spawn_end_margin: float = setting(ge=0.0)
    speed_factor: Normal = setting()
    slow_prob: float = probability()
    slow_factor: Range = setting(gt=0.0, le=1.0)
    lane_change_prob: float = probability()
    lane_change_duration_s: Range = setting(ge=0.5)
    lane_change_start: Range = setting(ge=0.0)
    lane_change_min_speed: float = setting(ge=0.0)
    lane_change_min_distance: float = setting(ge=1.0)
    lane_change_clearance: float = setting(ge=0.0)
    double_parked_prob: float = probability()
    double_parked_ego_lane_prob: float = probability()
    double_parked_ahead: Range = setting(gt=0.0)
    double_parked_position: Range = setting(ge=0.0, le=1.0)
    double_parked_lateral: Range = setting(ge=0.0)
    double_parked_end_clearance: float = setting(ge=0.0)
    double_parked_gap: float = setting(ge=0.0)
    curb_parked_per_100m: Range = setting(ge=0.0)
    curb_gap: float = setting(ge=0.0)
    curb_parked_max_length: float = setting(gt=0.0)
    curb_parked_spacing: float = setting(ge=0.0)
    kerb_clearance: Range = setting(ge=0.0)
    crossing_clearance: float = setting(ge=0.0)

    def __post_init__(self) -> None:
        require(len(self.classes) > 0, "classes", "expected a non-empty mapping")
        require(sum(c.weight for c in self.classes.values()) > 0, "classes", "class weights must not all be zero")


@dataclass(frozen=True)
class IDMConfig:
    comfort_decel: float = setting(gt=0.0)
    max_decel: float = setting(gt=0.0)
    min_gap: float = setting(gt=0.0)
    time_headway: Range = setting(gt=0.0)
    exponent: float = setting(gt=0.0)
    yellow_decel: float = setting(gt=0.0)
    curve_lateral_acc: float = setting(gt=0.0)
    stop_buffer: float = setting(ge=0.0)
    stop_overshoot: float = setting(ge=0.0)
    initial_speed_passes: int = setting(ge=0)

    def __post_init__(self) -> None:
        require(self.max_decel >= self.comfort_decel, "max_decel", "must be >= idm.comfort_decel")


@dataclass(frozen=True)
class CyclistConfig:
    prob: float = probability()
    count: Range = setting(ge=0.0)
    speed: Range = setting(gt=0.0)
    edge_clearance: float = setting(ge=0.0)
    end_clearance: float = setting(ge=0.0)
    spawn_gap: float = setting(ge=0.0)
    max_accel: float = setting(gt=0.0)
    time_headway: float = setting(gt=0.0)
    length: Normal = setting()
    width: Normal = setting()


@dataclass(frozen=True)
class PedestrianConfig:
    sidewalk_per_100m: Range = setting(ge=0.0)
    speed: Range = setting(gt=0.0)
    standing_prob: float = probability()
    crossing_prob: float = probability()
    crossing_count: Range = setting(ge=1.0)
    waiting_prob: float = probability()
    jaywalk_prob: float = probability()
    crossing_progress: Range = setting()
    yield_lateral: float = setting(ge=0.0)
    yield_lookahead_s: float = setting(ge=0.0)
    forward_prob: float = probability()
    crossing_lateral: float = setting(ge=0.0, le=1.0)
    waiting_position: Range = setting(ge=0.0)
    jaywalk_position: Range = setting(ge=0.0, le=1.0)
    jaywalk_half_width: float = setting(gt=0.0)
    corner_radius: float = setting(ge=0.0)
    length: Normal = setting()
    width: Normal = setting()


@dataclass(frozen=True)
class StaticConfig:
    prob: float = probability()
    count: Range = setting(ge=0.0)
    size: Range = setting(gt=0.0)
    lane_intrusion: Range = setting(ge=0.0)
    spacing: float = setting(ge=0.0)
    clearance: Range = setting(ge=0.0)


@dataclass(frozen=True)
class EgoConfig:
    length: float = setting(ge=0.5, le=20.0)
    width: float = setting(ge=0.5, le=5.0)
    speed_factor: Normal = setting()
    leader_prob: float = probability()
    leader_gap: Range = setting(ge=0.0)
    leader_headway: Range = setting(ge=0.0)
    follower_prob: float = probability()
    follower_gap: Range = setting(ge=0.0)
    start_s: Range = setting(ge=0.0)
    intersection_distance: Range = setting(ge=0.0)
    route_accel: float = setting(ge=0.0)
    route_margin: float = setting(ge=0.0)
    crawl_speed: float = setting(ge=0.0)
    crawl_keep_prob: float = probability()
    max_redraws: int = setting(ge=0)


@dataclass(frozen=True)
class SyntheticConfig:
    """All settings of :class:`~sparq.scenes.synthetic.SyntheticSource` (one section per YAML key)."""

    dt: float = setting(gt=0.0, le=1.0)
    history: int = setting(ge=2)
    horizon: int = setting(ge=1)
    warmup_s: float = setting(ge=0.0)
    warmup_dt: float = setting(gt=0.0, le=0.5)
    history_substeps: int = setting(ge=1)
    agent_radius: float = setting(gt=0.0)
    spawn_margin: float = setting(ge=0.0)
    spawn_lookahead: float = setting(ge=0.0, le=1.0)
    path_extension: float = setting(ge=1.0)
    overlap_margin: float = setting(ge=0.0)
    world_offset: float = setting(ge=0.0, le=1e5)
    lane_spacing: float = setting(ge=0.05, le=1.0)
    connector_spacing: float = setting(ge=0.05, le=1.0)
    line_spacing: float = setting(ge=0.05)
    families: dict[str, float] = setting(ge=0.0)  # map family -> weight
    road: RoadConfig = setting()
    straight: StraightConfig = setting()
    curved: CurvedConfig = setting()
    intersection: IntersectionConfig = setting()
    merge: MergeConfig = setting()
    signals: SignalConfig = setting()
    vehicles: VehicleConfig = setting()
    idm: IDMConfig = setting()
    cyclists: CyclistConfig = setting()
    pedestrians: PedestrianConfig = setting()
    static: StaticConfig = setting()
    ego: EgoConfig = setting()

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
