"""Typed, validated settings of the synthetic world, built from ``conf/generator/synthetic.yaml``.

The YAML (or the keyword arguments Hydra passes to :class:`~sparq.scenes.synthetic.SyntheticSource`)
is turned once into frozen dataclasses of plain Python numbers, so the hot path never touches
OmegaConf. Every check raises :class:`sparq.config.ConfigError` naming the offending key.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

from sparq.config import ConfigError, require

FAMILIES = ("straight", "curved", "intersection4", "intersection_t", "merge")


# ---- small value types ------------------------------------------------------------------------
@dataclass(frozen=True)
class Range:
    """A closed interval ``[lo, hi]`` sampled uniformly."""

    lo: float
    hi: float

    def sample(self, rng: np.random.Generator, size: int | None = None) -> Any:
        if size is None:
            return self.lo + (self.hi - self.lo) * rng.random()
        return rng.uniform(self.lo, self.hi, size)

    def sample_int(self, rng: np.random.Generator) -> int:
        return int(rng.integers(int(self.lo), int(self.hi) + 1))


@dataclass(frozen=True)
class Normal:
    """A clipped normal distribution ``{mean, std, min, max}``."""

    mean: float
    std: float
    lo: float
    hi: float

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


# ---- readers that validate and name the key ------------------------------------------------------
def _get(d: Mapping, key: str, path: str) -> Any:
    if key not in d:
        raise ConfigError(f"config key {path + key!r}: missing")
    return _plain(d[key])


def _num(d: Mapping, key: str, path: str, *, lo: float | None = None, hi: float | None = None,
         lo_open: bool = False) -> float:
    v = _get(d, key, path)
    require(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
            path + key, f"expected a finite number, got {v!r}")
    if lo is not None:
        if lo_open:
            require(v > lo, path + key, f"must be > {lo}, got {v}")
        else:
            require(v >= lo, path + key, f"must be >= {lo}, got {v}")
    if hi is not None:
        require(v <= hi, path + key, f"must be <= {hi}, got {v}")
    return float(v)


def _int(d: Mapping, key: str, path: str, *, lo: int) -> int:
    v = _get(d, key, path)
    require(isinstance(v, int) and not isinstance(v, bool), path + key, f"expected an integer, got {v!r}")
    require(v >= lo, path + key, f"must be >= {lo}, got {v}")
    return int(v)


def _item(v: Any, name: str) -> dict[str, Any]:
    """A list entry wrapped so the readers above report it under the name ``name``."""
    return {name: v}


def _prob(d: Mapping, key: str, path: str) -> float:
    return _num(d, key, path, lo=0.0, hi=1.0)


def _range(d: Mapping, key: str, path: str, *, lo: float | None = None, lo_open: bool = False,
           hi: float | None = None) -> Range:
    v = _get(d, key, path)
    require(isinstance(v, (list, tuple)) and len(v) == 2, path + key, f"expected [min, max], got {v!r}")
    pair = {"min": v[0], "max": v[1]}
    a = _num(pair, "min", path + key + ".", lo=lo, hi=hi, lo_open=lo_open)
    b = _num(pair, "max", path + key + ".", lo=lo, hi=hi, lo_open=lo_open)
    require(a <= b, path + key, f"min {a} > max {b}")
    return Range(a, b)


def _normal(d: Mapping, key: str, path: str, *, lo_open: float | None = 0.0) -> Normal:
    v = _get(d, key, path)
    require(isinstance(v, Mapping), path + key, "expected a mapping {mean, std, min, max}")
    p = path + key + "."
    n = Normal(_num(v, "mean", p), _num(v, "std", p, lo=0.0), _num(v, "min", p, lo=lo_open, lo_open=True),
               _num(v, "max", p, lo=lo_open, lo_open=True))
    require(n.lo <= n.hi, path + key, f"min {n.lo} > max {n.hi}")
    return n


def _section(d: Mapping, key: str) -> Mapping:
    v = _get(d, key, "")
    require(isinstance(v, Mapping), key, "expected a mapping")
    return v


# ---- sections ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class RoadConfig:
    lanes_per_direction: tuple[int, ...]
    lanes_per_direction_weights: tuple[float, ...]
    lane_width: Range
    oncoming_prob: float
    oncoming_same_lanes_prob: float
    urban_speed_limit: float
    sidewalk_offset: Range

    @staticmethod
    def read(d: Mapping) -> RoadConfig:
        p = "road."
        n = _get(d, "lanes_per_direction", p)
        key = p + "lanes_per_direction"
        require(isinstance(n, (list, tuple)) and len(n) > 0, key, "expected a non-empty list of lane counts")
        for i, x in enumerate(n):
            _int(_item(x, f"{key}[{i}]"), f"{key}[{i}]", "", lo=1)  # zero lanes is not a road
            require(x <= 6, f"{key}[{i}]", f"at most 6 lanes per direction are supported, got {x}")
        w = _get(d, "lanes_per_direction_weights", p)
        key = p + "lanes_per_direction_weights"
        require(isinstance(w, (list, tuple)) and len(w) == len(n), key,
                f"expected one weight per entry of road.lanes_per_direction ({len(n)}), got {w!r}")
        for i, x in enumerate(w):
            _num(_item(x, f"{key}[{i}]"), f"{key}[{i}]", "", lo=0.0)
        require(sum(w) > 0, key, "weights must not all be zero")
        return RoadConfig(tuple(int(x) for x in n), tuple(float(x) for x in w),
                          _range(d, "lane_width", p, lo=2.0, hi=6.0),
                          _prob(d, "oncoming_prob", p), _prob(d, "oncoming_same_lanes_prob", p),
                          _num(d, "urban_speed_limit", p, lo=0.0, lo_open=True),
                          _range(d, "sidewalk_offset", p, lo=0.5))


@dataclass(frozen=True)
class StraightConfig:
    speed_limit: Range
    length: Range
    crosswalk_prob: float
    crosswalk_position: Range
    crosswalk_width: Range
    stop_line_gap: float

    @staticmethod
    def read(d: Mapping) -> StraightConfig:
        p = "straight."
        return StraightConfig(_range(d, "speed_limit", p, lo=0.0, lo_open=True, hi=40.0),
                              _range(d, "length", p, lo=100.0), _prob(d, "crosswalk_prob", p),
                              _range(d, "crosswalk_position", p, lo=0.05, hi=0.95),
                              _range(d, "crosswalk_width", p, lo=0.5, lo_open=True),
                              _num(d, "stop_line_gap", p, lo=0.0))


@dataclass(frozen=True)
class CurvedConfig:
    speed_limit: Range
    radius: Range
    turn_angle_deg: Range
    left_prob: float
    max_arc_length: float
    lead_in: Range
    lead_out: float
    max_lateral_acc: float

    @staticmethod
    def read(d: Mapping) -> CurvedConfig:
        p = "curved."
        return CurvedConfig(_range(d, "speed_limit", p, lo=0.0, lo_open=True, hi=40.0),
                            _range(d, "radius", p, lo=20.0), _range(d, "turn_angle_deg", p, lo=0.0, hi=180.0),
                            _prob(d, "left_prob", p),
                            _num(d, "max_arc_length", p, lo=0.0, lo_open=True), _range(d, "lead_in", p, lo=10.0),
                            _num(d, "lead_out", p, lo=100.0), _num(d, "max_lateral_acc", p, lo=0.0, lo_open=True))


@dataclass(frozen=True)
class IntersectionConfig:
    speed_limit: Range
    arm_length: Range
    box_margin: Range
    crosswalk_prob: float
    crosswalk_width: Range
    crosswalk_gap: float
    stop_line_gap: float
    turn_weights: tuple[float, float, float]  # straight, left, right

    @staticmethod
    def read(d: Mapping) -> IntersectionConfig:
        p = "intersection."
        tw = _get(d, "turn_weights", p)
        require(isinstance(tw, Mapping), p + "turn_weights", "expected {straight, left, right}")
        w = tuple(_num(tw, k, p + "turn_weights.", lo=0.0) for k in ("straight", "left", "right"))
        require(sum(w) > 0, p + "turn_weights", "weights must not all be zero")
        return IntersectionConfig(_range(d, "speed_limit", p, lo=0.0, lo_open=True, hi=40.0),
                                  _range(d, "arm_length", p, lo=80.0), _range(d, "box_margin", p, lo=0.0),
                                  _prob(d, "crosswalk_prob", p), _range(d, "crosswalk_width", p, lo=0.5, lo_open=True),
                                  _num(d, "crosswalk_gap", p, lo=0.0), _num(d, "stop_line_gap", p, lo=0.0), w)


@dataclass(frozen=True)
class MergeConfig:
    speed_limit: Range
    length: Range
    merge_position: Range
    ramp_offset: Range
    ramp_length: Range
    ramp_lead_in: float
    ramp_ego_prob: float
    ego_merge_clearance: float
    ego_ramp_end_clearance: float

    @staticmethod
    def read(d: Mapping) -> MergeConfig:
        p = "merge."
        c = MergeConfig(_range(d, "speed_limit", p, lo=0.0, lo_open=True, hi=40.0), _range(d, "length", p, lo=150.0),
                        _range(d, "merge_position", p, lo=0.0, lo_open=True), _range(d, "ramp_offset", p, lo=5.0),
                        _range(d, "ramp_length", p, lo=20.0), _num(d, "ramp_lead_in", p, lo=10.0),
                        _prob(d, "ramp_ego_prob", p), _num(d, "ego_merge_clearance", p, lo=0.0),
                        _num(d, "ego_ramp_end_clearance", p, lo=0.0))
        require(c.merge_position.hi < c.length.lo - 100.0, p + "merge_position",
                "must leave at least 100 m of main road after the merge")
        return c


@dataclass(frozen=True)
class SignalConfig:
    green_s: Range
    yellow_s: float
    all_red_s: float
    pedestrian_phase_s: Range
    red_start_prob: float

    @staticmethod
    def read(d: Mapping) -> SignalConfig:
        p = "signals."
        return SignalConfig(_range(d, "green_s", p, lo=0.0, lo_open=True), _num(d, "yellow_s", p, lo=0.0),
                            _num(d, "all_red_s", p, lo=0.0), _range(d, "pedestrian_phase_s", p, lo=0.0, lo_open=True),
                            _prob(d, "red_start_prob", p))


@dataclass(frozen=True)
class VehicleClass:
    name: str
    weight: float
    length: Normal
    width: Normal
    max_accel: Range


@dataclass(frozen=True)
class VehicleConfig:
    classes: tuple[VehicleClass, ...]
    density_per_100m: Range
    spawn_gap: Range
    spawn_end_margin: float
    speed_factor: Normal
    slow_prob: float
    slow_factor: Range
    lane_change_prob: float
    lane_change_duration_s: Range
    lane_change_start: Range
    lane_change_min_speed: float
    lane_change_min_distance: float
    lane_change_clearance: float
    double_parked_prob: float
    double_parked_ego_lane_prob: float
    double_parked_ahead: Range
    double_parked_position: Range
    double_parked_lateral: Range
    double_parked_end_clearance: float
    double_parked_gap: float
    curb_parked_per_100m: Range
    curb_gap: float
    curb_parked_max_length: float
    curb_parked_spacing: float
    kerb_clearance: Range
    crossing_clearance: float

    @staticmethod
    def read(d: Mapping) -> VehicleConfig:
        p = "vehicles."
        cls = _get(d, "classes", p)
        require(isinstance(cls, Mapping) and len(cls) > 0, p + "classes", "expected a non-empty mapping")
        classes = []
        for name, c in cls.items():
            q = f"{p}classes.{name}."
            require(isinstance(c, Mapping), q[:-1], "expected a mapping")
            classes.append(VehicleClass(str(name), _num(c, "weight", q, lo=0.0), _normal(c, "length", q),
                                        _normal(c, "width", q), _range(c, "max_accel", q, lo=0.0, lo_open=True)))
        require(sum(c.weight for c in classes) > 0, p + "classes", "class weights must not all be zero")
        return VehicleConfig(
            tuple(classes), _range(d, "density_per_100m", p, lo=0.0), _range(d, "spawn_gap", p, lo=0.0, lo_open=True),
            _num(d, "spawn_end_margin", p, lo=0.0),
            _normal(d, "speed_factor", p), _prob(d, "slow_prob", p), _range(d, "slow_factor", p, lo=0.0, lo_open=True, hi=1.0),
            _prob(d, "lane_change_prob", p), _range(d, "lane_change_duration_s", p, lo=0.5),
            _range(d, "lane_change_start", p, lo=0.0), _num(d, "lane_change_min_speed", p, lo=0.0),
            _num(d, "lane_change_min_distance", p, lo=1.0), _num(d, "lane_change_clearance", p, lo=0.0),
            _prob(d, "double_parked_prob", p),
            _prob(d, "double_parked_ego_lane_prob", p), _range(d, "double_parked_ahead", p, lo=0.0, lo_open=True),
            _range(d, "double_parked_position", p, lo=0.0, hi=1.0), _range(d, "double_parked_lateral", p, lo=0.0),
            _num(d, "double_parked_end_clearance", p, lo=0.0), _num(d, "double_parked_gap", p, lo=0.0),
            _range(d, "curb_parked_per_100m", p, lo=0.0), _num(d, "curb_gap", p, lo=0.0),
            _num(d, "curb_parked_max_length", p, lo=0.0, lo_open=True), _num(d, "curb_parked_spacing", p, lo=0.0),
            _range(d, "kerb_clearance", p, lo=0.0), _num(d, "crossing_clearance", p, lo=0.0))


@dataclass(frozen=True)
class IDMConfig:
    comfort_decel: float
    max_decel: float
    min_gap: float
    time_headway: Range
    exponent: float
    yellow_decel: float
    curve_lateral_acc: float
    stop_buffer: float
    stop_overshoot: float
    initial_speed_passes: int

    @staticmethod
    def read(d: Mapping) -> IDMConfig:
        p = "idm."
        c = IDMConfig(_num(d, "comfort_decel", p, lo=0.0, lo_open=True), _num(d, "max_decel", p, lo=0.0, lo_open=True),
                      _num(d, "min_gap", p, lo=0.0, lo_open=True), _range(d, "time_headway", p, lo=0.0, lo_open=True),
                      _num(d, "exponent", p, lo=0.0, lo_open=True), _num(d, "yellow_decel", p, lo=0.0, lo_open=True),
                      _num(d, "curve_lateral_acc", p, lo=0.0, lo_open=True),
                      _num(d, "stop_buffer", p, lo=0.0), _num(d, "stop_overshoot", p, lo=0.0),
                      _int(d, "initial_speed_passes", p, lo=0))
        require(c.max_decel >= c.comfort_decel, p + "max_decel", "must be >= idm.comfort_decel")
        return c


@dataclass(frozen=True)
class CyclistConfig:
    prob: float
    count: Range
    speed: Range
    edge_clearance: float
    end_clearance: float
    spawn_gap: float
    max_accel: float
    time_headway: float
    length: Normal
    width: Normal

    @staticmethod
    def read(d: Mapping) -> CyclistConfig:
        p = "cyclists."
        return CyclistConfig(_prob(d, "prob", p), _range(d, "count", p, lo=0.0), _range(d, "speed", p, lo=0.0, lo_open=True),
                             _num(d, "edge_clearance", p, lo=0.0), _num(d, "end_clearance", p, lo=0.0),
                             _num(d, "spawn_gap", p, lo=0.0), _num(d, "max_accel", p, lo=0.0, lo_open=True),
                             _num(d, "time_headway", p, lo=0.0, lo_open=True), _normal(d, "length", p), _normal(d, "width", p))


@dataclass(frozen=True)
class PedestrianConfig:
    sidewalk_per_100m: Range
    speed: Range
    standing_prob: float
    crossing_prob: float
    crossing_count: Range
    waiting_prob: float
    jaywalk_prob: float
    crossing_progress: Range
    yield_lateral: float
    yield_lookahead_s: float
    forward_prob: float
    crossing_lateral: float
    waiting_position: Range
    jaywalk_position: Range
    jaywalk_half_width: float
    corner_radius: float
    length: Normal
    width: Normal

    @staticmethod
    def read(d: Mapping) -> PedestrianConfig:
        p = "pedestrians."
        return PedestrianConfig(
            _range(d, "sidewalk_per_100m", p, lo=0.0), _range(d, "speed", p, lo=0.0, lo_open=True),
            _prob(d, "standing_prob", p), _prob(d, "crossing_prob", p), _range(d, "crossing_count", p, lo=1.0),
            _prob(d, "waiting_prob", p), _prob(d, "jaywalk_prob", p), _range(d, "crossing_progress", p),
            _num(d, "yield_lateral", p, lo=0.0), _num(d, "yield_lookahead_s", p, lo=0.0),
            _prob(d, "forward_prob", p), _num(d, "crossing_lateral", p, lo=0.0, hi=1.0),
            _range(d, "waiting_position", p, lo=0.0), _range(d, "jaywalk_position", p, lo=0.0, hi=1.0),
            _num(d, "jaywalk_half_width", p, lo=0.0, lo_open=True), _num(d, "corner_radius", p, lo=0.0),
            _normal(d, "length", p), _normal(d, "width", p))


@dataclass(frozen=True)
class StaticConfig:
    prob: float
    count: Range
    size: Range
    lane_intrusion: Range
    spacing: float
    clearance: Range

    @staticmethod
    def read(d: Mapping) -> StaticConfig:
        p = "static."
        return StaticConfig(_prob(d, "prob", p), _range(d, "count", p, lo=0.0), _range(d, "size", p, lo=0.0, lo_open=True),
                            _range(d, "lane_intrusion", p, lo=0.0), _num(d, "spacing", p, lo=0.0),
                            _range(d, "clearance", p, lo=0.0))


@dataclass(frozen=True)
class EgoConfig:
    length: float
    width: float
    speed_factor: Normal
    leader_prob: float
    leader_gap: Range
    leader_headway: Range
    follower_prob: float
    follower_gap: Range
    start_s: Range
    intersection_distance: Range
    route_accel: float
    route_margin: float
    crawl_speed: float
    crawl_keep_prob: float
    max_redraws: int

    @staticmethod
    def read(d: Mapping) -> EgoConfig:
        p = "ego."
        return EgoConfig(_num(d, "length", p, lo=0.5, hi=20.0), _num(d, "width", p, lo=0.5, hi=5.0),
                         _normal(d, "speed_factor", p), _prob(d, "leader_prob", p), _range(d, "leader_gap", p, lo=0.0),
                         _range(d, "leader_headway", p, lo=0.0),
                         _prob(d, "follower_prob", p), _range(d, "follower_gap", p, lo=0.0), _range(d, "start_s", p, lo=0.0),
                         _range(d, "intersection_distance", p, lo=0.0), _num(d, "route_accel", p, lo=0.0),
                         _num(d, "route_margin", p, lo=0.0), _num(d, "crawl_speed", p, lo=0.0),
                         _prob(d, "crawl_keep_prob", p), int(_num(d, "max_redraws", p, lo=0.0)))


@dataclass(frozen=True)
class SyntheticConfig:
    """All settings of :class:`~sparq.scenes.synthetic.SyntheticSource` (one section per YAML key)."""

    dt: float
    history: int
    horizon: int
    warmup_s: float
    warmup_dt: float
    history_substeps: int
    agent_radius: float
    spawn_margin: float
    spawn_lookahead: float
    path_extension: float
    overlap_margin: float
    world_offset: float
    lane_spacing: float
    connector_spacing: float
    line_spacing: float
    family_names: tuple[str, ...]
    family_weights: tuple[float, ...]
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
        d = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else _plain(cfg)
        d = {k: v for k, v in d.items() if k != "_target_"}
        known = {f.name for f in fields(SyntheticConfig)} - {"family_names", "family_weights"} | {"families"}
        unknown = sorted(set(d) - known)
        require(not unknown, unknown[0] if unknown else "", "unknown key")
        fam = _section(d, "families")
        require(len(fam) > 0, "families", "needs at least one family with a weight")
        for name, w in fam.items():
            require(name in FAMILIES, f"families.{name}", f"unknown family (known: {', '.join(FAMILIES)})")
            _num(fam, name, "families.", lo=0.0)
        require(sum(fam.values()) > 0, "families", "weights must not all be zero")
        c = SyntheticConfig(
            dt=_num(d, "dt", "", lo=0.0, lo_open=True, hi=1.0), history=_int(d, "history", "", lo=2),
            horizon=_int(d, "horizon", "", lo=1), warmup_s=_num(d, "warmup_s", "", lo=0.0),
            warmup_dt=_num(d, "warmup_dt", "", lo=0.0, lo_open=True, hi=0.5),
            history_substeps=_int(d, "history_substeps", "", lo=1),
            agent_radius=_num(d, "agent_radius", "", lo=0.0, lo_open=True),
            spawn_margin=_num(d, "spawn_margin", "", lo=0.0),
            spawn_lookahead=_num(d, "spawn_lookahead", "", lo=0.0, hi=1.0),
            path_extension=_num(d, "path_extension", "", lo=1.0),
            overlap_margin=_num(d, "overlap_margin", "", lo=0.0), world_offset=_num(d, "world_offset", "", lo=0.0, hi=1e5),
            lane_spacing=_num(d, "lane_spacing", "", lo=0.05, hi=1.0),
            connector_spacing=_num(d, "connector_spacing", "", lo=0.05, hi=1.0),
            line_spacing=_num(d, "line_spacing", "", lo=0.05),
            family_names=tuple(fam), family_weights=tuple(float(w) for w in fam.values()),
            road=RoadConfig.read(_section(d, "road")), straight=StraightConfig.read(_section(d, "straight")),
            curved=CurvedConfig.read(_section(d, "curved")),
            intersection=IntersectionConfig.read(_section(d, "intersection")),
            merge=MergeConfig.read(_section(d, "merge")), signals=SignalConfig.read(_section(d, "signals")),
            vehicles=VehicleConfig.read(_section(d, "vehicles")), idm=IDMConfig.read(_section(d, "idm")),
            cyclists=CyclistConfig.read(_section(d, "cyclists")),
            pedestrians=PedestrianConfig.read(_section(d, "pedestrians")),
            static=StaticConfig.read(_section(d, "static")), ego=EgoConfig.read(_section(d, "ego")))
        return c


def _plain(d: Any) -> Any:
    """Nested mappings/sequences (possibly OmegaConf containers) as plain dicts/lists."""
    if isinstance(d, DictConfig) or OmegaConf.is_config(d):
        return OmegaConf.to_container(d, resolve=True)
    if isinstance(d, Mapping):
        return {k: _plain(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_plain(v) for v in d]
    return d
