"""Perception-failure injection: paper Algorithm 1 (SPEC section 7).

For each failure a monitor position ``p_mon`` is sampled, near an existing agent with
probability ``p_near`` ("prioritise failures near existing agents"), else around the ego. The
anchor agent is drawn uniformly, or (:func:`anchor_weights`) weighted by how soon the ego reaches
it along its route and how close it is to the route: a monitor's reports that matter concern
the space the ego drives into. Then exactly one of three branches applies:

1. the scene has no agents: the failure is a random plausible vehicle on a lane;
   perceived = scene, monitored = scene + failure;
2. no agent within ``r_near`` of ``p_mon``: the failure is the state of a random agent of the
   scene (the monitor flags something already perceived, so labels equal those without
   failure; this teaches the general safety-filter behaviour); perceived = scene,
   monitored = scene + failure. With ``mode: phantom`` the borrowed state is moved to
   ``p_mon`` instead (heading snapped to a lane there), creating a missed agent anywhere;
3. an agent is within ``r_near``: one of them, at random, is the missed agent;
   perceived = scene without it, monitored = scene.

A fourth kind, ``BRANCH_FALSE_REPORT``, is made by the report model (:mod:`sparq.failures.report`),
not by Algorithm 1: the monitor reports an agent that is not there; perceived = monitored = scene.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from sparq.config import NonNegative, Positive, Probability, read_config, require
from sparq.scene.geometry import LaneIndex, project_few_to_polyline, route_centerline
from sparq.scene.model import HEADING, LENGTH, VEHICLE, VX, VY, WIDTH, X, Y, Scene

if TYPE_CHECKING:  # the labeller is only handed in
    from sparq.planning.labeller import LabelBatch, Labeller, PlanLabels

BRANCH_NO_AGENTS, BRANCH_NOT_NEARBY, BRANCH_MISSED_AGENT, BRANCH_FALSE_REPORT = 1, 2, 3, 4
BRANCH_NAMES = {1: "no_agents", 2: "not_nearby", 3: "missed_agent", 4: "false_report"}
# The true failure as a vector (SPEC 7; valid = 0: nothing was missed) and the index of each
# entry; the report the methods read extends it (sparq.failures.report.REPORT_FEATURES).
FAILURE_FEATURES = ("x", "y", "heading", "speed", "length", "width", "type", "valid")
FAILURE_DIM = len(FAILURE_FEATURES)
F_X, F_Y, F_HEADING, F_SPEED, F_LENGTH, F_WIDTH, F_TYPE, F_VALID = range(FAILURE_DIM)


@dataclass(frozen=True)
class PlausibleAgentConfig:
    """Branch 1: the random plausible agent placed on a lane of a scene without agents."""

    max_distance: Positive[float]  # m from the ego along the map
    speed_factor: NonNegative[tuple[float, float]]  # x lane speed limit, [lo, hi]
    vehicle_length: NonNegative[tuple[float, float]]  # m
    vehicle_width: NonNegative[tuple[float, float]]  # m

    def __post_init__(self) -> None:
        for k in ("speed_factor", "vehicle_length", "vehicle_width"):
            lo, hi = getattr(self, k)
            require(lo <= hi, k, f"must be [lo, hi] with lo <= hi, got {[lo, hi]}")


@dataclass(frozen=True)
class FailureConfig:
    """Settings of :func:`sample_failures` (defaults: ``conf/failure/paper.yaml``)."""

    mode: Literal["paper", "phantom"]
    p_near: Probability
    sigma_near: Positive[float]
    sigma_far: Positive[float]
    r_near: Positive[float]
    anchor_time_scale: Positive[float] | None
    anchor_lateral_scale: Positive[float]
    anchor_min_speed: Positive[float]
    anchor_behind_weight: Probability
    plausible: PlausibleAgentConfig
    phantom_snap_distance: float

    @classmethod
    def from_conf(cls, cfg: Any) -> FailureConfig:
        """Build from the YAML (``load_conf("failure/paper")``; its ``report`` is read by
        :class:`sparq.failures.report.ReportConfig`); see :func:`read_config`."""
        return read_config(cls, cfg, "failure", ignore=("_target_", "report"))


@dataclass(frozen=True)
class Failure:
    """One injected perception failure: the monitor's report and how it edits the scene."""

    branch: int  # BRANCH_NO_AGENTS, BRANCH_NOT_NEARBY, BRANCH_MISSED_AGENT or BRANCH_FALSE_REPORT
    monitor_xy: np.ndarray  # [2] sampled monitor position (scene frame)
    state: np.ndarray  # [7] the flagged agent's true state at t0 (scene frame; a false report: the ghost's)
    agent_type: int
    agent_index: int  # agent of the scene whose state was used, -1 for none
    history: np.ndarray | None = None  # [H, 7] history of the reported agent when known
    phantom: bool = False  # a borrowed state moved to the monitor position (mode: phantom): no body of the world

    @property
    def missed(self) -> bool:
        """Perception missed the reported agent (branch 3): the perceived scene lacks it and the
        monitored scene is the scene; otherwise the perceived scene is the scene and the
        monitored one adds the reported agent."""
        return self.branch == BRANCH_MISSED_AGENT

    @property
    def adds_agent(self) -> bool:
        """The monitored scene is the scene plus the flagged agent (branches 1 and 2)."""
        return self.branch in (BRANCH_NO_AGENTS, BRANCH_NOT_NEARBY)

    def perceived(self, scene: Scene) -> Scene:
        """What the ego's perception saw (the planner's input)."""
        return perceived_scene(scene, self.branch, self.agent_index)

    def monitored(self, scene: Scene) -> Scene:
        """The scene as the monitor says it is (the labels' ground truth)."""
        if not self.adds_agent:
            return scene
        hist = self.history if self.history is not None else self.state
        return scene.add_agent(hist, self.agent_type)

    def labels(self, labeller: Labeller, stored: bool = False) -> tuple[PlanLabels, PlanLabels]:
        """Labels of the labeller's plans on (perceived, monitored) scene, from the labeller's
        cached parts (the reported agent enters with its state at t0); ``stored``: as a
        dataset stores them (:meth:`Labeller.stored`)."""
        if self.missed:
            return labeller.without_agent(self.agent_index, stored), labeller.labels(stored)
        if not self.adds_agent:
            return labeller.labels(stored), labeller.labels(stored)
        return labeller.labels(stored), labeller.with_agent(self.state, self.agent_type, stored)

    def network_vector(self) -> np.ndarray:
        """The true failure ``[FAILURE_DIM]`` in ``FAILURE_FEATURES`` order (valid = 1; a false
        report: ``NO_FAILURE_VECTOR``, nothing was missed)."""
        if self.branch == BRANCH_FALSE_REPORT:
            return NO_FAILURE_VECTOR.copy()
        s = self.state
        v = np.empty(FAILURE_DIM)
        v[[F_X, F_Y, F_HEADING, F_LENGTH, F_WIDTH]] = s[[X, Y, HEADING, LENGTH, WIDTH]]
        v[F_SPEED], v[F_TYPE], v[F_VALID] = np.hypot(s[VX], s[VY]), float(self.agent_type), 1.0
        return v


NO_FAILURE_VECTOR = np.zeros(FAILURE_DIM)  # valid = 0: nothing was missed


@dataclass(frozen=True, eq=False)
class FailureLabels:
    """Rewards, monitored labels and candidates of ``K`` failures of one scene and plan set."""

    robustness: np.ndarray  # [K, N, 7] on the monitored scene
    reward: np.ndarray  # [K, N] on the monitored scene
    cls: np.ndarray  # [K, N] int8 on the monitored scene
    reward_perceived: np.ndarray  # [K, N] on the perceived scene
    candidate: np.ndarray  # [K] the plan the ego executes: chosen on the perceived scene


def failure_labels(labeller: Labeller, failures: list[Failure], stored: bool = False,
                   truth: Labeller | None = None) -> FailureLabels:
    """:meth:`Failure.labels` of every failure of ``failures`` at once (the same values): the
    missed agents' columns dropped in one step, the reported agents predicted and evaluated in
    one step, the scene's own labels shared.

    ``truth``: the labeller of the same plans whose agents follow their actual futures
    (:meth:`Labeller.with_futures`, ``labels.futures: actual``); the monitored labels come from it
    (a flagged agent of the scene, branch 2, follows that agent's actual future; an agent that is
    no body of the world, branch 1 or a phantom, its predicted one), the perceived labels and the
    candidate stay the planner's (predicted)."""
    K = len(failures)
    scene = labeller.labels(stored)
    truth_scene = scene if truth is None else truth.labels(stored)
    N = scene.reward.shape[0]
    rob = np.empty((K, N) + scene.robustness.shape[1:], scene.robustness.dtype)
    rew = np.empty((K, N), scene.reward.dtype)
    cls = np.empty((K, N), scene.cls.dtype)
    perceived = np.empty((K, N), scene.reward.dtype)
    missed = np.array([f.missed for f in failures], bool)
    adds = np.array([f.adds_agent for f in failures], bool)
    rob[~adds], rew[~adds], cls[~adds] = truth_scene.robustness, truth_scene.reward, truth_scene.cls
    perceived[~missed] = scene.reward
    if missed.any():
        dropped: LabelBatch = labeller.without_agents([f.agent_index for f in failures if f.missed], stored)
        perceived[missed] = dropped.reward
    if adds.any():
        reported = [f for f in failures if f.adds_agent]
        if truth is None:
            added: LabelBatch = labeller.with_agents(np.stack([f.state for f in reported]),
                                                     np.array([f.agent_type for f in reported]), stored)
        else:
            body = np.array([f.branch == BRANCH_NOT_NEARBY and not f.phantom for f in reported])
            cols = np.empty((truth.columns.shape[0], len(reported)))
            if body.any():
                cols[:, body] = truth.columns[:, [f.agent_index for f, b in zip(reported, body) if b]]
            if not body.all():
                rest = [f for f, b in zip(reported, body) if not b]
                cols[:, ~body] = truth.agent_columns(np.stack([f.state for f in rest]),
                                                     np.array([f.agent_type for f in rest]))
            added = truth.with_columns(cols, stored)
        rob[adds], rew[adds], cls[adds] = added.robustness, added.reward, added.cls
    if not scene.mask.any():
        raise ValueError("no valid plan to choose from")
    candidate = np.argmax(np.where(scene.mask, perceived, -np.inf), axis=-1)
    return FailureLabels(robustness=rob, reward=rew, cls=cls, reward_perceived=perceived, candidate=candidate)


def perceived_scene(scene: Scene, branch: int, agent_index: int) -> Scene:
    """The scene perception saw under a failure of ``branch`` (a missed agent is removed)."""
    return scene.remove_agent(agent_index) if branch == BRANCH_MISSED_AGENT else scene


def _plausible_state(scene: Scene, rng: np.random.Generator, cfg: FailureConfig) -> np.ndarray:
    m, ego = scene.map, scene.ego[-1]
    p = cfg.plausible
    d = np.linalg.norm(m.lane_xy - ego[:2], axis=1)
    lane_of = m.lane_index
    # Candidate centerline points within reach, excluding each lane's last point (no tangent).
    last = np.zeros(len(d), bool)
    last[m.lane_offsets[1:] - 1] = True
    cand = np.flatnonzero((d <= p.max_distance) & ~last & (d > 1e-9))
    if len(cand) == 0:
        cand = np.flatnonzero(~last)
    k = int(rng.choice(cand))
    tangent = m.lane_xy[k + 1] - m.lane_xy[k]
    heading = float(np.arctan2(tangent[1], tangent[0]))
    speed = float(rng.uniform(*p.speed_factor) * m.lane_speed_limit[lane_of[k]])
    return np.array([m.lane_xy[k, 0], m.lane_xy[k, 1], heading, speed * np.cos(heading),
                     speed * np.sin(heading), rng.uniform(*p.vehicle_length),
                     rng.uniform(*p.vehicle_width)])


def _phantom_state(scene: Scene, borrowed: np.ndarray, p_mon: np.ndarray, cfg: FailureConfig,
                   lane_index: LaneIndex) -> np.ndarray:
    s = np.array(borrowed, dtype=np.float64)
    speed = np.hypot(s[VX], s[VY])
    s[X], s[Y] = p_mon
    match = lane_index.lookup(p_mon[None], max_offset=cfg.phantom_snap_distance, require_inside=True)
    if match.lane[0] >= 0:
        s[HEADING] = match.heading[0]
    s[VX], s[VY] = speed * np.cos(s[HEADING]), speed * np.sin(s[HEADING])
    return s


def anchor_weights(scene: Scene, agents: np.ndarray, cfg: FailureConfig) -> np.ndarray | None:
    """Sampling weights ``[len(agents)]`` of the near-agent anchor, or ``None`` (uniform).

    With ``anchor_time_scale`` set, agent ``j`` at arc length ``s_j`` ahead of the ego along the
    ego's route centerline and lateral offset ``d_j`` from it weighs
    ``exp(-s_j / (v * anchor_time_scale)) * exp(-|d_j| / anchor_lateral_scale)`` (``v``: the ego's
    speed, at least ``anchor_min_speed``): agents the ego reaches soon, on or near its path.
    Agents behind the ego (``s_j < 0``) are further weighted by ``anchor_behind_weight``.
    """
    if len(agents) == 0 or (cfg.anchor_time_scale is None and cfg.anchor_behind_weight >= 1.0):
        return None
    ego = scene.ego[-1]
    pts = np.vstack([ego[None, :2], scene.agents[agents, -1, :2]])
    proj = project_few_to_polyline(pts, route_centerline(scene.map, scene.route))
    ahead, lateral = proj.s[1:] - proj.s[0], proj.d[1:]
    w = np.ones(len(agents))
    if cfg.anchor_time_scale is not None:
        reach = max(float(np.hypot(ego[VX], ego[VY])), cfg.anchor_min_speed) * cfg.anchor_time_scale
        w *= np.exp(-np.maximum(ahead, 0.0) / reach - np.abs(lateral) / cfg.anchor_lateral_scale)
    w = np.where(ahead < 0, w * cfg.anchor_behind_weight, w)
    return w / w.sum() if w.sum() > 0 else None


def sample_failures(scene: Scene, rng: np.random.Generator, cfg: FailureConfig,
                    num: int, lane_index: LaneIndex | None = None) -> list[Failure]:
    """Draw ``num`` failures for ``scene`` (Algorithm 1; the dataset sets ``num``: K per scene)."""
    present = np.flatnonzero(scene.agents_valid[:, -1])
    pos = scene.agents[present, -1, :2]
    ego_xy = scene.ego[-1, :2]
    if cfg.mode == "phantom" and lane_index is None:
        lane_index = LaneIndex(scene.map)
    out: list[Failure] = []
    weights = anchor_weights(scene, present, cfg)
    # ``rng.choice(len(present), p=weights)`` draws one uniform and inverts this cdf; inverting it
    # here gives the same index and random stream without re-checking ``weights`` every draw
    cdf = None if weights is None else np.cumsum(weights)
    if cdf is not None:
        cdf /= cdf[-1]
    for _ in range(num):
        if len(present) and rng.random() < cfg.p_near:
            pick = rng.choice(len(present)) if cdf is None else int(cdf.searchsorted(rng.random(), side="right"))
            anchor = pos[pick]
            p_mon = anchor + rng.normal(0.0, cfg.sigma_near, 2)
        else:
            p_mon = ego_xy + rng.normal(0.0, cfg.sigma_far, 2)
        if len(present) == 0:
            state = _plausible_state(scene, rng, cfg)
            out.append(Failure(BRANCH_NO_AGENTS, p_mon, state, VEHICLE, -1))
            continue
        gap = pos - p_mon
        nearby = present[np.sqrt((gap * gap).sum(axis=1)) <= cfg.r_near]  # np.linalg.norm, bit for bit
        if len(nearby) == 0:
            j = int(present[rng.integers(len(present))])
            hist = scene.agents[j]
            state = hist[-1].copy()
            phantom = cfg.mode == "phantom"
            if phantom:
                state = _phantom_state(scene, state, p_mon, cfg, lane_index)
                hist = None
            out.append(Failure(BRANCH_NOT_NEARBY, p_mon, state, int(scene.agents_type[j]), j,
                               None if hist is None else np.array(hist), phantom))
        else:
            j = int(nearby[rng.integers(len(nearby))])
            out.append(Failure(BRANCH_MISSED_AGENT, p_mon, scene.agents[j, -1].copy(),
                               int(scene.agents_type[j]), j, np.array(scene.agents[j])))
    return out
