"""Settings of the ScenarioNet scene source, validated from ``conf/generator/scenarionet.yaml``
by :func:`sparq.config.read_config` (bounds on the fields; errors name ``generator.<key>``)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from omegaconf import DictConfig, OmegaConf

from sparq.config import (
    NonNegative, NonNegativeInt, Positive, PositiveInt, load_conf, read_config, require, setting,
)

CONFIG_PATH = "generator"  # where the entry points compose this config
_PI = 3.1416  # rad, the largest heading tolerance (a little above pi, so that pi itself passes)


@dataclass(frozen=True)
class AgentSettings:
    radius: Positive[float]
    max_speed: float = setting(gt=0.0, le=80.0)
    max_size: float = setting(gt=0.0, le=30.0)
    repair_end_velocity: bool
    swap_wide_vehicles: bool
    other_type: int = setting(ge=0, le=3)
    types: dict[str, int] = setting(ge=0, le=3)


@dataclass(frozen=True)
class MapSettings:
    lane_spacing: float = setting(ge=0.05, le=1.0)
    line_spacing: float | None = setting(ge=0.05, le=5.0)
    min_lane_length: Positive[float]
    lane_types: tuple[str, ...]
    connector_types: tuple[str, ...]
    connector_if_interpolating: bool
    connector_if_no_polygon: bool
    default_lane_width: float = setting(gt=0.0, le=19.0)
    min_lane_width: Positive[float]
    max_lane_width: float = setting(gt=0.0, le=19.0)
    width_probe: Positive[float]
    default_speed_limit: float = setting(gt=0.0, le=80.0)
    max_speed_limit: float = setting(gt=0.0, le=80.0)
    speed_limit_ignore_datasets: tuple[str, ...]
    lane_polygons_as_areas: bool
    area_types: tuple[str, ...]
    road_edge_id_prefixes: tuple[str, ...]
    connectivity: Literal["auto", "log", "infer"]
    connect_distance: Positive[float]
    connect_heading: float = setting(gt=0.0, le=_PI)
    neighbours: Literal["auto", "log", "infer"]
    neighbour_heading: float = setting(gt=0.0, le=_PI)
    neighbour_min_offset: NonNegative[float]
    neighbour_max_offset: Positive[float]

    def __post_init__(self) -> None:
        require(len(self.lane_types) > 0, "lane_types", "needs at least one lane type")
        require(self.min_lane_width <= self.max_lane_width, "min_lane_width", "must be <= map.max_lane_width")
        require(self.neighbour_min_offset < self.neighbour_max_offset, "neighbour_min_offset",
                "must be < map.neighbour_max_offset")


@dataclass(frozen=True)
class RouteSettings:
    match_steps: PositiveInt
    match_max_offset: Positive[float] | None
    match_max_heading_error: float = setting(gt=0.0, le=_PI)
    fallback_max_offset: Positive[float]
    max_gap_lanes: NonNegativeInt
    max_search_nodes: PositiveInt
    max_backfill_lanes: NonNegativeInt
    max_extend_lanes: NonNegativeInt
    max_ego_offset: Positive[float]


@dataclass(frozen=True)
class LightSettings:
    states: dict[str, int] = setting(ge=0, le=3)  # ScenarioNet light state -> sparq light code


@dataclass(frozen=True)
class ScenarioNetConfig:
    """All settings of :class:`~sparq.scenes.scenarionet.ScenarioNetSource`."""

    paths: tuple[str, ...]
    file_pattern: str
    maps: tuple[str, ...]
    dt: float = setting(gt=0.0, le=1.0)
    history: PositiveInt
    horizon: PositiveInt
    stride: PositiveInt
    min_future: PositiveInt
    min_route_length: NonNegative[float]
    shuffle: bool
    cache_logs: PositiveInt
    resample_tolerance: NonNegative[float]
    logged_min_speed: Positive[float]
    agents: AgentSettings
    map: MapSettings
    lights: LightSettings
    route: RouteSettings

    def __post_init__(self) -> None:
        require(len(self.file_pattern) > 0, "file_pattern", "must be a non-empty glob pattern")
        require(self.min_future <= self.horizon, "min_future", f"must be <= horizon ({self.horizon})")

    @property
    def light_states(self) -> dict[str, int]:
        return self.lights.states

    @staticmethod
    def from_mapping(cfg: Mapping | DictConfig) -> ScenarioNetConfig:
        """Validate ``cfg`` (the YAML's keys; ``_target_`` ignored); raises ``ConfigError``."""
        d = OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)
        if isinstance(d.get("paths"), str):  # one path given as a string
            d["paths"] = [d["paths"]]
        return read_config(ScenarioNetConfig, d, CONFIG_PATH)

    @staticmethod
    def default(**overrides: Any) -> ScenarioNetConfig:
        """The shipped defaults (``conf/generator/scenarionet.yaml``) with dotted overrides."""
        return ScenarioNetConfig.from_mapping(load_conf("generator/scenarionet", **overrides))
