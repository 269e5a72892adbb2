"""Settings of the reachability baselines (defaults: ``conf/baseline/default.yaml``)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from omegaconf import DictConfig

from sparq.config import (
    ConfigError, NonNegative, Positive, PositiveInt, load_conf, read_config, require, setting,
)
from sparq.scene.model import CYCLIST, PEDESTRIAN, STATIC, VEHICLE

# Agent type index (sparq.scene.model) -> name of its control bounds; static agents do not move.
TYPE_NAMES = {VEHICLE: "vehicle", CYCLIST: "cyclist", PEDESTRIAN: "pedestrian", STATIC: None}
MOVING_TYPES = ("vehicle", "cyclist", "pedestrian")
Mode = Literal["min", "max"]


def _require_types(per_type: dict, key: str) -> None:
    """``per_type`` has exactly one entry per moving agent type (a typo is named)."""
    unknown = sorted(set(per_type) - set(MOVING_TYPES))
    require(not unknown, f"{key}.{unknown[0]}" if unknown else key,
            f"unknown agent type (known: {', '.join(MOVING_TYPES)})")
    missing = [t for t in MOVING_TYPES if t not in per_type]
    require(not missing, f"{key}.{missing[0]}" if missing else key, "missing")


@dataclass(frozen=True)
class AgentBounds:
    """Control bounds of one agent type's unicycle."""

    max_turn_rate: Positive[float]  # rad/s, |omega| <= max_turn_rate
    accel: tuple[float, float]  # m/s^2, [min, max]
    speed: NonNegative[tuple[float, float]]  # m/s, [min, max]

    def __post_init__(self) -> None:
        require(self.accel[0] <= 0 <= self.accel[1], "accel", f"must be [min <= 0, max >= 0], got {list(self.accel)}")
        require(self.speed[0] < self.speed[1], "speed", f"must be [min, max] with min < max, got {list(self.speed)}")


@dataclass(frozen=True)
class FRT3DSettings:
    grid: tuple[int, int, int] = setting(ge=8)  # cells in x, y, th
    margin_cells: NonNegative[float]


@dataclass(frozen=True)
class FRT4DSettings:
    grid: tuple[int, int, int, int] = setting(ge=8)  # cells in x, y, th, v
    margin_cells: NonNegative[float]
    speed_edges: dict[str, tuple[float, ...]]  # per agent type

    def __post_init__(self) -> None:
        _require_types(self.speed_edges, "speed_edges")


@dataclass(frozen=True)
class GameSettings:
    duration: Positive[float]  # s, the backward reachable tube's horizon
    ego_max_turn_rate: Positive[float]
    ego_mode: Mode
    agent_mode: Mode
    grid: tuple[int, int, int] = setting(ge=8)
    speed_shares: tuple[float, ...]
    extent: float = setting(gt=1.0)  # the grid must hold every state that can close in within the horizon

    def __post_init__(self) -> None:
        s = self.speed_shares
        require(len(s) >= 2 and s[0] == 0.0 and s[-1] == 1.0 and all(a < b for a, b in zip(s, s[1:])),
                "speed_shares", f"must increase from 0.0 to 1.0, got {list(s)}")


@dataclass(frozen=True)
class BaselineConfig:
    """Everything that defines the tables and their query (see the YAML's comments)."""

    cache_dir: str | None  # null: :func:`default_cache_dir`
    plan_steps: PositiveInt
    plan_dt: Positive[float]
    agents: dict[str, AgentBounds]
    ego_circles: PositiveInt
    accuracy: Literal["low", "medium", "high", "very_high"]
    cfl: float = setting(gt=0.0, le=1.0)
    initial_cells: float = setting(ge=1.0)
    border_cells: PositiveInt
    frt3d: FRT3DSettings
    frt4d: FRT4DSettings
    game: GameSettings

    def __post_init__(self) -> None:
        _require_types(self.agents, "agents")
        for name in MOVING_TYPES:
            e, (lo, hi) = self.frt4d.speed_edges[name], self.agents[name].speed
            require(len(e) >= 2 and all(x < y for x, y in zip(e, e[1:])) and e[0] == lo and e[-1] == hi,
                    f"frt4d.speed_edges.{name}",
                    f"must be increasing from the type's min speed {lo} to its max speed {hi}, got {list(e)}")

    @property
    def plan_horizon(self) -> float:
        return self.plan_steps * self.plan_dt

    @property
    def cache_path(self) -> Path:
        """Where the tables are cached."""
        return Path(self.cache_dir).expanduser() if self.cache_dir else default_cache_dir()

    @classmethod
    def from_conf(cls, conf: DictConfig | dict | None = None) -> BaselineConfig:
        """From ``conf/baseline`` (a missing one: the shipped default); see :func:`read_config`."""
        return read_config(cls, load_conf("baseline/default") if conf is None else conf, "baseline")

    def check_plans(self, num_steps: int) -> None:
        """Refuse plans whose number of steps after t0 differs from the tables' time grid."""
        if num_steps != self.plan_steps:
            raise ConfigError(f"the tables hold {self.plan_steps} steps but the plans have {num_steps} steps "
                              "after t0", key="baseline.plan_steps")


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/sparq/baselines`` (``~/.cache/sparq/baselines`` without it)."""
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "sparq" / "baselines"


__all__ = ["AgentBounds", "BaselineConfig", "TYPE_NAMES", "MOVING_TYPES", "default_cache_dir"]
