"""The three reachability baselines as plan classifiers with SPARQ's output.

Each baseline labels every plan exactly like SPARQ's ground truth is made: the rule hierarchy on
the *perceived* scene (:class:`~sparq.planning.labeller.Labeller`), with the collision term
against the missed agent replaced by the baseline's verdict -- a signed margin (m) between the
plan and the reported agent's tube, clipped like the collision rule -- then the same reward and
class thresholds (:mod:`sparq.planning.reward`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from sparq.evaluation.baselines.config import TYPE_NAMES, BaselineConfig
from sparq.evaluation.baselines.query import frt_margins, game_margins
from sparq.evaluation.baselines.tables import (
    FrtTable, GameTable, TableSpec, frt3d_spec, frt4d_specs, game_spec, load_tables,
)
from sparq.failures import F_VALID, FAILURE_DIM, R_SIZE_VALID, R_VELOCITY_VALID, REPORT_DIM, REPORT_FEATURES
from sparq.planning.labeller import Labeller, LabellerConfig, PlanLabels, default_config
from sparq.planning.plans import PHEADING, PSPEED, PX, PY, Plans
from sparq.planning.predict import predict_agent_state
from sparq.scene.model import HEADING, LENGTH, STATE_DIM, VX, VY, WIDTH, X, Y, Scene


@dataclass(frozen=True)
class Report:
    """The monitor's report of a missed agent: t0 state ``[7]`` (x, y, heading, vx, vy, length,
    width; scene frame), its type, and whether there is a report at all."""

    state: np.ndarray
    agent_type: int
    valid: bool = True

    @property
    def speed(self) -> float:
        return float(np.hypot(self.state[VX], self.state[VY]))

    @property
    def radius(self) -> float:
        """Circumradius (half the diagonal) of the agent's box."""
        return 0.5 * float(np.hypot(self.state[LENGTH], self.state[WIDTH]))

    @classmethod
    def from_any(cls, report) -> Report:
        """From a :class:`Report`, a :class:`~sparq.failures.injection.Failure`, ``None`` (no
        report), a full report ``[10]`` (``sparq.failures.REPORT_FEATURES``; one with unknown
        fields is refused: :func:`sparq.failures.complete_report` fills them) or the failure
        vector ``[8]`` (x, y, heading, speed, length, width, type, valid)."""
        if isinstance(report, Report):
            return report
        if report is None:
            return cls(np.zeros(STATE_DIM), 0, False)
        if hasattr(report, "state") and hasattr(report, "agent_type"):
            return cls(np.asarray(report.state, dtype=np.float64).reshape(STATE_DIM), int(report.agent_type))
        v = np.asarray(report, dtype=np.float64).reshape(-1)
        if v.shape == (REPORT_DIM,):
            if v[F_VALID] != 0 and not (v[R_VELOCITY_VALID] == 1 and v[R_SIZE_VALID] == 1):
                raise ValueError("report: velocity or size unknown (velocity_valid/size_valid = 0): a reachable tube "
                                 "needs a full state; fill the unknown fields first (sparq.failures.report_state)")
            v = v[:FAILURE_DIM]
        if v.shape != (FAILURE_DIM,):
            raise ValueError(f"report: expected a Failure, a Report, the {REPORT_DIM} report features "
                             f"({', '.join(REPORT_FEATURES)}) or the 8 failure features "
                             f"(x, y, heading, speed, length, width, type, valid), got shape {v.shape}")
        if v[7] == 0:
            return cls(np.zeros(STATE_DIM), 0, False)
        if not np.isfinite(v).all():
            raise ValueError(f"report: non-finite failure features {v.tolist()}")
        x, y, th, sp, ln, wd, ty = v[:7]
        if int(ty) != ty or int(ty) not in TYPE_NAMES:
            raise ValueError(f"report: agent type {ty} is not one of {sorted(TYPE_NAMES)}")
        return cls(np.array([x, y, th, sp * np.cos(th), sp * np.sin(th), ln, wd]), int(ty))


def ego_circles(length: float, width: float, count: int) -> tuple[np.ndarray, float]:
    """Offsets ``[count]`` along the ego's heading and radius of ``count`` equal circles that
    cover its ``length x width`` box."""
    seg = length / count
    offsets = -0.5 * length + seg * (np.arange(count) + 0.5)
    return offsets, float(np.hypot(0.5 * seg, 0.5 * width))


class ReachabilityBaseline(ABC):
    """A baseline: tables per agent type (built on first use, cached on disk) and the per-plan
    classification. ``build=False`` refuses missing tables instead of building them."""

    name: str = ""

    def __init__(self, cfg: BaselineConfig | None = None, labeller_cfg: LabellerConfig | None = None,
                 *, build: bool = True, progress: bool = True) -> None:
        self.cfg = BaselineConfig.from_conf() if cfg is None else cfg
        self.labeller_cfg = default_config() if labeller_cfg is None else labeller_cfg
        pred = self.labeller_cfg.predictor
        if int(pred.horizon_steps) != self.cfg.plan_steps or not np.isclose(pred.dt, self.cfg.plan_dt):
            from sparq.config import ConfigError
            raise ConfigError(f"({self.cfg.plan_steps}, {self.cfg.plan_dt}) must equal the predictor's "
                              f"horizon_steps/dt ({pred.horizon_steps}, {pred.dt})", key="baseline.plan_steps/plan_dt")
        self.build, self.progress = build, progress
        self._tables: dict[str, list] = {}

    # ---- tables ---------------------------------------------------------------------------
    @abstractmethod
    def specs(self, agent: str) -> list[TableSpec]:
        """The tables of one agent type."""

    def tables(self, agent: str) -> list:
        if agent not in self._tables:
            self._tables[agent] = load_tables(self.specs(agent), self.cfg.cache_path, self.build, self.progress)
        return self._tables[agent]

    def prepare(self) -> ReachabilityBaseline:
        """Load (building if needed) the tables of every moving agent type now."""
        for agent in self.cfg.agents:
            self.tables(agent)
        return self

    # ---- per plan ---------------------------------------------------------------------------
    @abstractmethod
    def _moving_margin(self, scene: Scene, report: Report, agent: str, traj: np.ndarray,
                       offsets: np.ndarray, ego_radius: float, cap: float) -> np.ndarray:
        """Unclipped margins ``[N]`` of plans ``traj [N, K+1, 6]`` to a moving agent's tube."""

    def margin(self, scene: Scene, report, traj: np.ndarray, cap: float = np.inf) -> np.ndarray:
        """Signed margin (m) ``[N]`` of plans ``traj [N, K+1, 6]`` to the reported agent's tube
        (``+inf`` without a report), margins above ``cap`` returned as ``cap``. A static agent's
        tube is its box's circumcircle."""
        rep = Report.from_any(report)
        traj = np.asarray(traj, dtype=np.float64)
        self.cfg.check_plans(traj.shape[1] - 1)
        if not rep.valid:
            return np.full(traj.shape[0], np.inf)
        ego = scene.ego[-1]
        offsets, ego_radius = ego_circles(float(ego[LENGTH]), float(ego[WIDTH]), self.cfg.ego_circles)
        agent = TYPE_NAMES[rep.agent_type]
        if agent is None:
            xy = traj[:, 1:, None, [PX, PY]] + offsets[None, None, :, None] * np.stack(
                [np.cos(traj[:, 1:, PHEADING]), np.sin(traj[:, 1:, PHEADING])], -1)[:, :, None, :]
            d = np.hypot(xy[..., 0] - rep.state[X], xy[..., 1] - rep.state[Y])
            return np.minimum(d.min(axis=(1, 2)) - ego_radius - rep.radius, cap)
        return self._moving_margin(scene, rep, agent, traj, offsets, ego_radius, cap)

    def collision_column(self, scene: Scene, report, plans: Plans) -> np.ndarray:
        """The collision robustness ``[N_valid]`` against the reported agent: the margin clipped to
        the collision rule's ``[-clip, clip]``."""
        clip = self.labeller_cfg.rules.clip
        return np.clip(self.margin(scene, report, plans.traj[plans.mask], cap=clip), -clip, clip)

    def labels(self, perceived_scene: Scene, report, plans: Plans | np.ndarray,
               labeller: Labeller | None = None) -> PlanLabels:
        """:class:`~sparq.planning.labeller.PlanLabels` of the plans: the rules on the perceived
        scene with the baseline's collision column for the reported agent. A ``labeller`` of
        (perceived_scene, plans) may be passed to share it between baselines."""
        if labeller is None:
            labeller = Labeller(perceived_scene, plans, self.labeller_cfg)
        elif labeller.scene is not perceived_scene:
            raise ValueError("labels: the labeller was built for another scene")
        return labeller.with_column(self.collision_column(perceived_scene, report, labeller.plans))

    def classify(self, perceived_scene: Scene, report, plans: Plans | np.ndarray,
                 labeller: Labeller | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(robustness [N, 7], reward [N], classes [N])`` of every plan, like SPARQ's labels
        (0 Safe, 1 Risky, 2 Critical; padded plans Critical)."""
        lab = self.labels(perceived_scene, report, plans, labeller)
        return lab.robustness, lab.reward, lab.cls


class FRT3D(ReachabilityBaseline):
    """Forward reachable tube of the reported agent at constant speed (the value function
    parameterised by the speed: the unit-speed table scaled by the reported speed)."""

    name = "frt3d"

    def specs(self, agent: str) -> list[TableSpec]:
        return [frt3d_spec(self.cfg, agent)]

    def table(self, agent: str) -> FrtTable:
        return self.tables(agent)[0]

    def tube_inflation(self, table: FrtTable, speed: float) -> np.ndarray:
        """Metres ``[K+1]`` the tube is inflated by at query time at each plan step: growing
        linearly from 0 at t0 to ``frt3d.margin_cells`` cells at the horizon, at ``speed`` (the
        level set's lag behind the true tube grows with time: conf/baseline/default.yaml)."""
        K1 = table.sdf.shape[0]
        return self.cfg.frt3d.margin_cells * table.cell * speed * np.arange(K1) / max(K1 - 1, 1)

    def _moving_margin(self, scene, report, agent, traj, offsets, ego_radius, cap):
        t = self.table(agent)
        return frt_margins(traj[..., [PX, PY]], traj[..., PHEADING], offsets,
                           ego_radius + report.radius + self.tube_inflation(t, report.speed),
                           report.state[[X, Y, HEADING]], report.speed, t, cap)


class FRT4D(ReachabilityBaseline):
    """Forward reachable tube of the reported agent with bounded acceleration and turn rate (the
    table of the reported speed's interval; speeds outside the type's range are clamped to it)."""

    name = "frt4d"

    def specs(self, agent: str) -> list[TableSpec]:
        return frt4d_specs(self.cfg, agent)

    def table(self, agent: str, speed: float) -> FrtTable:
        edges = np.asarray(self.cfg.frt4d.speed_edges[agent])
        v = min(max(speed, edges[0]), edges[-1])
        i = int(np.clip(np.searchsorted(edges, v, side="right") - 1, 0, len(edges) - 2))
        return self.tables(agent)[i]

    def tube_inflation(self, table: FrtTable, speed: float) -> float:
        """Metres the tube is inflated by at query time (``frt4d.margin_cells`` cells, every step)."""
        return self.cfg.frt4d.margin_cells * table.cell

    def _moving_margin(self, scene, report, agent, traj, offsets, ego_radius, cap):
        t = self.table(agent, report.speed)
        return frt_margins(traj[..., [PX, PY]], traj[..., PHEADING], offsets,
                           ego_radius + report.radius + self.tube_inflation(t, report.speed),
                           report.state[[X, Y, HEADING]], 1.0, t, cap)


class TwoPlayerGame(ReachabilityBaseline):
    """Two-player game: at every plan step, the relative state of the ego (on the plan) and the
    reported agent (on its predicted nominal future) inside the game's backward reachable tube
    means both can steer into a collision within the game's horizon. The collision radius is the
    sum of both boxes' circumradii."""

    name = "game"

    def specs(self, agent: str) -> list[TableSpec]:
        return [game_spec(self.cfg, agent, self.cfg.game.extent)]

    def table(self, agent: str) -> GameTable:
        return self.tables(agent)[0]

    def _moving_margin(self, scene, report, agent, traj, offsets, ego_radius, cap):
        future = predict_agent_state(scene, report.state, report.agent_type, self.labeller_cfg.predictor)
        ego = scene.ego[-1]
        radius = 0.5 * float(np.hypot(ego[LENGTH], ego[WIDTH])) + report.radius
        return game_margins(traj[..., [PX, PY, PHEADING, PSPEED]], future, report.speed, radius,
                            self.table(agent), cap)


BASELINES: dict[str, type[ReachabilityBaseline]] = {"frt3d": FRT3D, "frt4d": FRT4D, "game": TwoPlayerGame}
# Names of Table I of the paper.
DISPLAY_NAMES = {"frt3d": "FRT (3D)", "frt4d": "FRT (4D)", "game": "2P-Game"}


def make_baseline(name: str, cfg: BaselineConfig | None = None, labeller_cfg: LabellerConfig | None = None,
                  **kw) -> ReachabilityBaseline:
    """The baseline ``name`` (one of :data:`BASELINES`: ``frt3d``, ``frt4d``, ``game``)."""
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; choose one of {sorted(BASELINES)}")
    return BASELINES[name](cfg, labeller_cfg, **kw)


def make_baselines(cfg: BaselineConfig | None = None, labeller_cfg: LabellerConfig | None = None,
                   names: tuple[str, ...] = tuple(BASELINES), **kw) -> dict[str, ReachabilityBaseline]:
    """Every baseline of ``names``, sharing one config."""
    cfg = BaselineConfig.from_conf() if cfg is None else cfg
    return {n: make_baseline(n, cfg, labeller_cfg, **kw) for n in names}


__all__ = ["Report", "ReachabilityBaseline", "FRT3D", "FRT4D", "TwoPlayerGame", "BASELINES",
           "DISPLAY_NAMES", "make_baseline", "make_baselines", "ego_circles"]
