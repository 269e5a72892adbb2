"""Settings of the ScenarioNet scene source, validated from ``conf/generator/scenarionet.yaml``."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from omegaconf import DictConfig, OmegaConf

from sparq.config import load_conf, require


def _plain(d: Any) -> Any:
    if OmegaConf.is_config(d):
        return OmegaConf.to_container(d, resolve=True)
    if isinstance(d, Mapping):
        return {k: _plain(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_plain(v) for v in d]
    return d


def _num(d: Mapping, key: str, prefix: str, *, lo: float | None = None, hi: float | None = None,
         lo_open: bool = False, allow_none: bool = False) -> float | None:
    name = prefix + key
    require(key in d, name, "missing")
    v = d[key]
    if v is None and allow_none:
        return None
    require(isinstance(v, (int, float)) and not isinstance(v, bool), name, f"must be a number, got {v!r}")
    v = float(v)
    if lo is not None:
        require(v > lo if lo_open else v >= lo, name, f"must be {'>' if lo_open else '>='} {lo}, got {v}")
    if hi is not None:
        require(v <= hi, name, f"must be <= {hi}, got {v}")
    return v


def _int(d: Mapping, key: str, prefix: str, *, lo: int) -> int:
    name = prefix + key
    require(key in d, name, "missing")
    v = d[key]
    require(isinstance(v, int) and not isinstance(v, bool), name, f"must be an integer, got {v!r}")
    require(v >= lo, name, f"must be >= {lo}, got {v}")
    return int(v)


def _bool(d: Mapping, key: str, prefix: str) -> bool:
    require(key in d, prefix + key, "missing")
    require(isinstance(d[key], bool), prefix + key, f"must be true or false, got {d[key]!r}")
    return bool(d[key])


def _strs(d: Mapping, key: str, prefix: str) -> tuple[str, ...]:
    require(key in d, prefix + key, "missing")
    v = d[key]
    require(isinstance(v, (list, tuple)) and all(isinstance(x, str) for x in v), prefix + key,
            f"must be a list of strings, got {v!r}")
    return tuple(v)


def _choice(d: Mapping, key: str, prefix: str, options: tuple[str, ...]) -> str:
    require(key in d, prefix + key, "missing")
    require(d[key] in options, prefix + key, f"must be one of {list(options)}, got {d[key]!r}")
    return str(d[key])


def _int_map(d: Mapping, key: str, prefix: str, lo: int, hi: int) -> dict[str, int]:
    name = prefix + key
    require(isinstance(d.get(key), Mapping), name, "must be a mapping of names to integers")
    out = {}
    for k, v in d[key].items():
        require(isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi, f"{name}.{k}",
                f"must be an integer in [{lo}, {hi}], got {v!r}")
        out[str(k)] = int(v)
    return out


def _section(d: Mapping, key: str, known: set[str]) -> Mapping:
    require(isinstance(d.get(key), Mapping), key, "missing section")
    unknown = sorted(set(d[key]) - known)
    require(not unknown, f"{key}.{unknown[0]}" if unknown else key, "unknown key")
    return d[key]


@dataclass(frozen=True)
class AgentSettings:
    radius: float
    max_speed: float
    max_size: float
    repair_end_velocity: bool
    swap_wide_vehicles: bool
    other_type: int
    types: dict[str, int]


@dataclass(frozen=True)
class MapSettings:
    lane_spacing: float
    min_lane_length: float
    lane_types: tuple[str, ...]
    connector_types: tuple[str, ...]
    connector_if_interpolating: bool
    connector_if_no_polygon: bool
    default_lane_width: float
    min_lane_width: float
    max_lane_width: float
    width_probe: float
    default_speed_limit: float
    max_speed_limit: float
    speed_limit_ignore_datasets: tuple[str, ...]
    lane_polygons_as_areas: bool
    area_types: tuple[str, ...]
    road_edge_id_prefixes: tuple[str, ...]
    connectivity: str
    connect_distance: float
    connect_heading: float
    neighbours: str
    neighbour_heading: float
    neighbour_min_offset: float
    neighbour_max_offset: float


@dataclass(frozen=True)
class RouteSettings:
    match_steps: int
    match_max_offset: float | None
    match_max_heading_error: float
    fallback_max_offset: float
    max_gap_lanes: int
    max_search_nodes: int
    max_backfill_lanes: int
    max_extend_lanes: int
    max_ego_offset: float


@dataclass(frozen=True)
class ScenarioNetConfig:
    """All settings of :class:`~sparq.scenes.scenarionet.ScenarioNetSource`."""

    paths: tuple[str, ...]
    file_pattern: str
    maps: tuple[str, ...]
    dt: float
    history: int
    horizon: int
    stride: int
    min_future: int
    min_route_length: float
    shuffle: bool
    cache_logs: int
    resample_tolerance: float
    logged_min_speed: float
    agents: AgentSettings
    map: MapSettings
    light_states: dict[str, int]
    route: RouteSettings

    @staticmethod
    def from_mapping(cfg: Mapping | DictConfig) -> ScenarioNetConfig:
        """Validate ``cfg`` (the YAML's keys; ``_target_`` ignored); raises ``ConfigError``."""
        d = {k: v for k, v in _plain(cfg).items() if k != "_target_"}
        top = {f.name for f in fields(ScenarioNetConfig)} - {"light_states"} | {"lights"}
        unknown = sorted(set(d) - top)
        require(not unknown, unknown[0] if unknown else "", "unknown key")
        paths = d.get("paths")
        if isinstance(paths, str):
            paths = [paths]
        require(isinstance(paths, (list, tuple)) and all(isinstance(p, str) for p in paths), "paths",
                f"must be a list of files, directories or glob patterns, got {paths!r}")
        require(isinstance(d.get("file_pattern"), str) and d["file_pattern"], "file_pattern",
                "must be a non-empty glob pattern")
        a = _section(d, "agents", {f.name for f in fields(AgentSettings)})
        m = _section(d, "map", {f.name for f in fields(MapSettings)})
        r = _section(d, "route", {f.name for f in fields(RouteSettings)})
        lights = _section(d, "lights", {"states"})
        agents = AgentSettings(
            radius=_num(a, "radius", "agents.", lo=0.0, lo_open=True),
            max_speed=_num(a, "max_speed", "agents.", lo=0.0, lo_open=True, hi=80.0),
            max_size=_num(a, "max_size", "agents.", lo=0.0, lo_open=True, hi=30.0),
            repair_end_velocity=_bool(a, "repair_end_velocity", "agents."),
            swap_wide_vehicles=_bool(a, "swap_wide_vehicles", "agents."),
            other_type=_int(a, "other_type", "agents.", lo=0),
            types=_int_map(a, "types", "agents.", 0, 3))
        require(agents.other_type <= 3, "agents.other_type", "must be in 0..3")
        mp = MapSettings(
            lane_spacing=_num(m, "lane_spacing", "map.", lo=0.05, hi=1.0),
            min_lane_length=_num(m, "min_lane_length", "map.", lo=0.0, lo_open=True),
            lane_types=_strs(m, "lane_types", "map."), connector_types=_strs(m, "connector_types", "map."),
            connector_if_interpolating=_bool(m, "connector_if_interpolating", "map."),
            connector_if_no_polygon=_bool(m, "connector_if_no_polygon", "map."),
            default_lane_width=_num(m, "default_lane_width", "map.", lo=0.0, lo_open=True, hi=19.0),
            min_lane_width=_num(m, "min_lane_width", "map.", lo=0.0, lo_open=True),
            max_lane_width=_num(m, "max_lane_width", "map.", lo=0.0, lo_open=True, hi=19.0),
            width_probe=_num(m, "width_probe", "map.", lo=0.0, lo_open=True),
            default_speed_limit=_num(m, "default_speed_limit", "map.", lo=0.0, lo_open=True, hi=80.0),
            max_speed_limit=_num(m, "max_speed_limit", "map.", lo=0.0, lo_open=True, hi=80.0),
            speed_limit_ignore_datasets=_strs(m, "speed_limit_ignore_datasets", "map."),
            lane_polygons_as_areas=_bool(m, "lane_polygons_as_areas", "map."),
            area_types=_strs(m, "area_types", "map."),
            road_edge_id_prefixes=_strs(m, "road_edge_id_prefixes", "map."),
            connectivity=_choice(m, "connectivity", "map.", ("auto", "log", "infer")),
            connect_distance=_num(m, "connect_distance", "map.", lo=0.0, lo_open=True),
            connect_heading=_num(m, "connect_heading", "map.", lo=0.0, lo_open=True, hi=3.1416),
            neighbours=_choice(m, "neighbours", "map.", ("auto", "log", "infer")),
            neighbour_heading=_num(m, "neighbour_heading", "map.", lo=0.0, lo_open=True, hi=3.1416),
            neighbour_min_offset=_num(m, "neighbour_min_offset", "map.", lo=0.0),
            neighbour_max_offset=_num(m, "neighbour_max_offset", "map.", lo=0.0, lo_open=True))
        require(len(mp.lane_types) > 0, "map.lane_types", "needs at least one lane type")
        require(mp.min_lane_width <= mp.max_lane_width, "map.min_lane_width", "must be <= map.max_lane_width")
        require(mp.neighbour_min_offset < mp.neighbour_max_offset, "map.neighbour_min_offset",
                "must be < map.neighbour_max_offset")
        route = RouteSettings(
            match_steps=_int(r, "match_steps", "route.", lo=1),
            match_max_offset=_num(r, "match_max_offset", "route.", lo=0.0, lo_open=True, allow_none=True),
            match_max_heading_error=_num(r, "match_max_heading_error", "route.", lo=0.0, lo_open=True, hi=3.1416),
            fallback_max_offset=_num(r, "fallback_max_offset", "route.", lo=0.0, lo_open=True),
            max_gap_lanes=_int(r, "max_gap_lanes", "route.", lo=0),
            max_search_nodes=_int(r, "max_search_nodes", "route.", lo=1),
            max_backfill_lanes=_int(r, "max_backfill_lanes", "route.", lo=0),
            max_extend_lanes=_int(r, "max_extend_lanes", "route.", lo=0),
            max_ego_offset=_num(r, "max_ego_offset", "route.", lo=0.0, lo_open=True))
        c = ScenarioNetConfig(
            paths=tuple(paths), file_pattern=d["file_pattern"], maps=_strs(d, "maps", ""),
            dt=_num(d, "dt", "", lo=0.0, lo_open=True, hi=1.0), history=_int(d, "history", "", lo=1),
            horizon=_int(d, "horizon", "", lo=1), stride=_int(d, "stride", "", lo=1),
            min_future=_int(d, "min_future", "", lo=1),
            min_route_length=_num(d, "min_route_length", "", lo=0.0),
            shuffle=_bool(d, "shuffle", ""), cache_logs=_int(d, "cache_logs", "", lo=1),
            resample_tolerance=_num(d, "resample_tolerance", "", lo=0.0),
            logged_min_speed=_num(d, "logged_min_speed", "", lo=0.0, lo_open=True),
            agents=agents, map=mp, light_states=_int_map(lights, "states", "lights.", 0, 3), route=route)
        require(c.min_future <= c.horizon, "min_future", f"must be <= horizon ({c.horizon})")
        return c

    @staticmethod
    def default(**overrides: Any) -> ScenarioNetConfig:
        """The shipped defaults (``conf/generator/scenarionet.yaml``) with dotted overrides."""
        return ScenarioNetConfig.from_mapping(load_conf("generator/scenarionet", **overrides))
