"""Settings of the ScenarioNet scene source, validated from ``conf/generator/scenarionet.yaml``
by :func:`sparq.config.read_config` (bounds on the fields; errors name ``generator.<key>``)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from omegaconf import DictConfig, OmegaConf

from sparq.config import load_conf, read_config, require, setting

CONFIG_PATH = "generator"  # where the entry points compose this config
_PI = 3.1416  # rad, the largest heading tolerance (a little above pi, so that pi itself passes)


@dataclass(frozen=True)
class AgentSettings:
    radius: float = setting(gt=0.0)
    max_speed: float = setting(gt=0.0, le=80.0)
    max_size: float = setting(gt=0.0, le=30.0)
    repair_end_velocity: bool = setting()
    swap_wide_vehicles: bool = setting()
    other_type: int = setting(ge=0, le=3)
    types: dict[str, int] = setting(ge=0, le=3)


@dataclass(frozen=True)
class MapSettings:
    lane_spacing: float = setting(ge=0.05, le=1.0)
    min_lane_length: float = setting(gt=0.0)
    lane_types: tuple[str, ...] = setting()
    connector_types: tuple[str, ...] = setting()
    connector_if_interpolating: bool = setting()
    connector_if_no_polygon: bool = setting()
    default_lane_width: float = setting(gt=0.0, le=19.0)
    min_lane_width: float = setting(gt=0.0)
    max_lane_width: float = setting(gt=0.0, le=19.0)
    width_probe: float = setting(gt=0.0)
    default_speed_limit: float = setting(gt=0.0, le=80.0)
    max_speed_limit: float = setting(gt=0.0, le=80.0)
    speed_limit_ignore_datasets: tuple[str, ...] = setting()
    lane_polygons_as_areas: bool = setting()
    area_types: tuple[str, ...] = setting()
    road_edge_id_prefixes: tuple[str, ...] = setting()
    connectivity: Literal["auto", "log", "infer"] = setting()
    connect_distance: float = setting(gt=0.0)
    connect_heading: float = setting(gt=0.0, le=_PI)
    neighbours: Literal["auto", "log", "infer"] = setting()
    neighbour_heading: float = setting(gt=0.0, le=_PI)
    neighbour_min_offset: float = setting(ge=0.0)
    neighbour_max_offset: float = setting(gt=0.0)

    def __post_init__(self) -> None:
        require(len(self.lane_types) > 0, "lane_types", "needs at least one lane type")
        require(self.min_lane_width <= self.max_lane_width, "min_lane_width", "must be <= map.max_lane_width")
        require(self.neighbour_min_offset < self.neighbour_max_offset, "neighbour_min_offset",
                "must be < map.neighbour_max_offset")


@dataclass(frozen=True)
class RouteSettings:
    match_steps: int = setting(ge=1)
    match_max_offset: float | None = setting(gt=0.0)
    match_max_heading_error: float = setting(gt=0.0, le=_PI)
    fallback_max_offset: float = setting(gt=0.0)
    max_gap_lanes: int = setting(ge=0)
    max_search_nodes: int = setting(ge=1)
    max_backfill_lanes: int = setting(ge=0)
    max_extend_lanes: int = setting(ge=0)
    max_ego_offset: float = setting(gt=0.0)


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
    history: int = setting(ge=1)
    horizon: int = setting(ge=1)
    stride: int = setting(ge=1)
    min_future: int = setting(ge=1)
    min_route_length: float = setting(ge=0.0)
    shuffle: bool = setting()
    cache_logs: int = setting(ge=1)
    resample_tolerance: float = setting(ge=0.0)
    logged_min_speed: float = setting(gt=0.0)
    agents: AgentSettings = setting()
    map: MapSettings = setting()
    lights: LightSettings = setting()
    route: RouteSettings = setting()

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
