"""Settings of the reachability baselines (defaults: ``conf/baseline/default.yaml``)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from sparq.config import ConfigError, load_conf, require
from sparq.scene.model import CYCLIST, PEDESTRIAN, STATIC, VEHICLE

# Agent type index (sparq.scene.model) -> name of its control bounds; static agents do not move.
TYPE_NAMES = {VEHICLE: "vehicle", CYCLIST: "cyclist", PEDESTRIAN: "pedestrian", STATIC: None}
MOVING_TYPES = ("vehicle", "cyclist", "pedestrian")
ACCURACIES = ("low", "medium", "high", "very_high")
MODES = ("min", "max")


@dataclass(frozen=True)
class AgentBounds:
    """Control bounds of one agent type's unicycle."""

    max_turn_rate: float  # rad/s, |omega| <= max_turn_rate
    accel: tuple[float, float]  # m/s^2, [min, max]
    speed: tuple[float, float]  # m/s, [min, max]


@dataclass(frozen=True)
class BaselineConfig:
    """Everything that defines the tables and their query (see the YAML's comments)."""

    cache_dir: Path
    plan_steps: int
    plan_dt: float
    agents: dict[str, AgentBounds]
    ego_circles: int
    accuracy: str
    cfl: float
    initial_cells: float
    border_cells: int
    frt3d_grid: tuple[int, int, int]
    frt4d_grid: tuple[int, int, int, int]
    frt3d_margin_cells: float
    frt4d_margin_cells: float
    frt4d_speed_edges: dict[str, tuple[float, ...]]
    game_horizon: float
    game_ego_max_turn_rate: float
    game_ego_mode: str
    game_agent_mode: str
    game_grid: tuple[int, int, int]
    game_speed_shares: tuple[float, ...]
    game_extent: float

    @property
    def plan_horizon(self) -> float:
        return self.plan_steps * self.plan_dt

    @classmethod
    def from_conf(cls, conf: DictConfig | dict | None = None) -> BaselineConfig:
        """From ``conf/baseline`` (a missing one: the shipped default); checks every value."""
        conf = load_conf("baseline/default") if conf is None else conf
        d = OmegaConf.to_container(conf, resolve=True) if isinstance(conf, DictConfig) else dict(conf)
        for sec in ("agents", "frt3d", "frt4d", "game"):
            require(isinstance(d.get(sec), dict), f"baseline.{sec}", "missing section")
        agents = {}
        for name in MOVING_TYPES:
            a = d["agents"].get(name)
            require(isinstance(a, dict), f"baseline.agents.{name}", "missing agent type")
            b = AgentBounds(float(a["max_turn_rate"]), tuple(map(float, a["accel"])), tuple(map(float, a["speed"])))
            key = f"baseline.agents.{name}"
            require(b.max_turn_rate > 0, f"{key}.max_turn_rate", f"must be > 0 rad/s, got {b.max_turn_rate}")
            require(len(b.accel) == 2 and b.accel[0] <= 0 <= b.accel[1], f"{key}.accel",
                    f"must be [min <= 0, max >= 0], got {list(b.accel)}")
            require(len(b.speed) == 2 and 0 <= b.speed[0] < b.speed[1], f"{key}.speed",
                    f"must be [min, max] with 0 <= min < max, got {list(b.speed)}")
            agents[name] = b
        edges = {}
        for name in MOVING_TYPES:
            e = tuple(map(float, d["frt4d"]["speed_edges"].get(name, ())))
            lo, hi = agents[name].speed
            require(len(e) >= 2 and all(x < y for x, y in zip(e, e[1:])) and e[0] == lo and e[-1] == hi,
                    f"baseline.frt4d.speed_edges.{name}",
                    f"must be increasing from the type's min speed {lo} to its max speed {hi}, got {list(e)}")
            edges[name] = e
        g = d["game"]
        cache = d.get("cache_dir")
        c = cls(
            cache_dir=Path(cache).expanduser() if cache else default_cache_dir(),
            plan_steps=int(d["plan_steps"]), plan_dt=float(d["plan_dt"]), agents=agents,
            ego_circles=int(d["ego_circles"]), accuracy=str(d["accuracy"]), cfl=float(d["cfl"]),
            initial_cells=float(d["initial_cells"]), border_cells=int(d["border_cells"]),
            frt3d_grid=tuple(int(n) for n in d["frt3d"]["grid"]),
            frt4d_grid=tuple(int(n) for n in d["frt4d"]["grid"]), frt4d_speed_edges=edges,
            frt3d_margin_cells=float(d["frt3d"]["margin_cells"]), frt4d_margin_cells=float(d["frt4d"]["margin_cells"]),
            game_horizon=float(g["duration"]), game_ego_max_turn_rate=float(g["ego_max_turn_rate"]),
            game_ego_mode=str(g["ego_mode"]), game_agent_mode=str(g["agent_mode"]),
            game_grid=tuple(int(n) for n in g["grid"]),
            game_speed_shares=tuple(float(s) for s in g["speed_shares"]), game_extent=float(g["extent"]))
        c.validate()
        return c

    def validate(self) -> None:
        require(self.plan_steps >= 1, "baseline.plan_steps", f"must be >= 1, got {self.plan_steps}")
        require(self.plan_dt > 0, "baseline.plan_dt", f"must be > 0 s, got {self.plan_dt}")
        require(self.ego_circles >= 1, "baseline.ego_circles", f"must be >= 1, got {self.ego_circles}")
        require(self.accuracy in ACCURACIES, "baseline.accuracy", f"must be one of {ACCURACIES}, got {self.accuracy!r}")
        require(0 < self.cfl <= 1, "baseline.cfl", f"must be in (0, 1], got {self.cfl}")
        require(self.initial_cells >= 1, "baseline.initial_cells", f"must be >= 1 cell, got {self.initial_cells}")
        for key, m in (("frt3d", self.frt3d_margin_cells), ("frt4d", self.frt4d_margin_cells)):
            require(m >= 0, f"baseline.{key}.margin_cells", f"must be >= 0 cells, got {m}")
        require(self.border_cells >= 1, "baseline.border_cells", f"must be >= 1 cell, got {self.border_cells}")
        for key, grid, n in (("frt3d.grid", self.frt3d_grid, 3), ("frt4d.grid", self.frt4d_grid, 4),
                             ("game.grid", self.game_grid, 3)):
            require(len(grid) == n and all(k >= 8 for k in grid), f"baseline.{key}",
                    f"needs {n} sizes of >= 8 cells, got {list(grid)}")
        require(self.game_horizon > 0, "baseline.game.duration", f"must be > 0 s, got {self.game_horizon}")
        require(self.game_ego_max_turn_rate > 0, "baseline.game.ego_max_turn_rate",
                f"must be > 0 rad/s, got {self.game_ego_max_turn_rate}")
        for key, mode in (("ego_mode", self.game_ego_mode), ("agent_mode", self.game_agent_mode)):
            require(mode in MODES, f"baseline.game.{key}", f"must be one of {MODES}, got {mode!r}")
        require(self.game_extent > 1.0, "baseline.game.extent",
                f"must be > 1 (the grid must hold every state that can close in within the horizon), got {self.game_extent}")
        s = self.game_speed_shares
        require(len(s) >= 2 and s[0] == 0.0 and s[-1] == 1.0 and all(a < b for a, b in zip(s, s[1:])),
                "baseline.game.speed_shares", f"must increase from 0.0 to 1.0, got {list(s)}")

    def check_plans(self, num_steps: int) -> None:
        """Refuse plans whose number of steps after t0 differs from the tables' time grid."""
        if num_steps != self.plan_steps:
            raise ConfigError(f"config key 'baseline.plan_steps': the tables hold {self.plan_steps} "
                              f"steps but the plans have {num_steps} steps after t0")


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/sparq/baselines`` (``~/.cache/sparq/baselines`` without it)."""
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "sparq" / "baselines"


__all__ = ["AgentBounds", "BaselineConfig", "TYPE_NAMES", "MOVING_TYPES", "default_cache_dir"]
