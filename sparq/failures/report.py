"""The monitor's report of a missed agent is an estimate, not the truth (SPEC 7.1).

``failure`` is the true missed agent, what the labels see; ``report`` is what the monitor says,
what every method (the network, the rule check, the reachability baselines) reads. A report
model (``conf/failure/report/<model>.yaml``, ``failure.report``) turns the one into the other:

- ``exact``: the true state (the paper's data; a test oracle);
- ``noisy``: the true state with Gaussian errors on position, heading, speed and size;
- ``position``: a position estimate only: heading, speed and size unknown.

Every model may miss (no report although an agent was missed: ``miss_prob``) and report where
nothing was missed (``false_report_prob``: the labels are then the perceived scene's). The
report vector (``REPORT_FEATURES``) is the failure vector plus a validity flag per field group
(``valid``: there is a report and its position; ``velocity_valid``: heading and speed;
``size_valid``: length and width). A field whose group is not valid is 0 and means nothing;
what the rule checks assume there is ``failure.report.unknown``.

The same functions serve the dataset, the evaluation and the closed loop, so that a model is
deployed on the report model it was trained on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from sparq.config import NonNegative, Positive, Probability, read_config, require
from sparq.failures.injection import (
    BRANCH_FALSE_REPORT, F_HEADING, F_LENGTH, F_SPEED, F_TYPE, F_VALID, F_WIDTH, F_X, F_Y, FAILURE_DIM,
    FAILURE_FEATURES, Failure,
)
from sparq.planning.reward import CRITICAL
from sparq.scene.geometry import wrap_angle
from sparq.scene.model import HEADING, LENGTH, VX, VY, WIDTH, X, Y, Scene

if TYPE_CHECKING:  # the labeller is only handed in
    from sparq.planning.labeller import Labeller, PlanLabels

REPORT_FEATURES = FAILURE_FEATURES + ("velocity_valid", "size_valid")
REPORT_DIM = len(REPORT_FEATURES)
R_VELOCITY_VALID, R_SIZE_VALID = FAILURE_DIM, FAILURE_DIM + 1
NO_REPORT = np.zeros(REPORT_DIM)  # valid = 0: "no monitor report"
REPORT_GROUPS = {"valid": ("x", "y", "type"), "velocity_valid": ("heading", "speed"),
                 "size_valid": ("length", "width")}
REPORT_MODELS = ("exact", "noisy", "position")


@dataclass(frozen=True)
class UnknownFieldsConfig:
    """What the rule checks assume for the fields a report leaves out (a position-only report):
    the point rule check takes the middle of each range, the Monte-Carlo one draws from it."""

    lane_snap_distance: Positive[float]  # m: heading of the nearest lane this close, else the ego's
    speed_factor: NonNegative[tuple[float, float]]  # x the speed limit of that lane (ego's lane speed otherwise)
    off_lane_speed: NonNegative[tuple[float, float]]  # m/s where no lane is near
    length: Positive[tuple[float, float]]  # m
    width: Positive[tuple[float, float]]  # m

    def __post_init__(self) -> None:
        for k in ("speed_factor", "off_lane_speed", "length", "width"):
            lo, hi = getattr(self, k)
            require(lo <= hi, k, f"must be [lo, hi] with lo <= hi, got {[lo, hi]}")


@dataclass(frozen=True)
class ReportConfig:
    """A report model (``conf/failure/report/*.yaml``); see the module docstring."""

    model: Literal["exact", "noisy", "position"]
    position_std: NonNegative[float]  # m, per axis (noisy and position)
    heading_std: NonNegative[float]  # rad (noisy)
    speed_std: NonNegative[float]  # m/s (noisy)
    size_std: NonNegative[float]  # relative error of length and width (noisy)
    miss_prob: Probability
    false_report_prob: Probability
    unknown: UnknownFieldsConfig

    @classmethod
    def from_conf(cls, cfg: Any) -> ReportConfig:
        """Build from the YAML (``load_conf("failure/report/noisy")``); see :func:`read_config`."""
        return read_config(cls, cfg, "failure.report")

    def describe(self) -> dict[str, Any]:
        """The model as JSON (stored with every sample and in a bundle's ``monitor.json``)."""
        return asdict(self)


def as_report(vector: Any) -> np.ndarray:
    """A report ``[REPORT_DIM]`` from a report or a bare failure vector ``[FAILURE_DIM]`` (the
    latter is a full report: every field group valid when ``valid`` is)."""
    v = np.asarray(vector, dtype=np.float64).reshape(-1)
    if v.shape == (REPORT_DIM,):
        return v
    if v.shape == (FAILURE_DIM,):
        return np.concatenate([v, [v[F_VALID], v[F_VALID]]])
    raise ValueError(f"report: expected {REPORT_DIM} values ({', '.join(REPORT_FEATURES)}) or a full report of "
                     f"{FAILURE_DIM} ({', '.join(FAILURE_FEATURES)}), got shape {np.shape(vector)}")


def exact_report(state: np.ndarray, agent_type: int) -> np.ndarray:
    """The report ``[REPORT_DIM]`` that says exactly ``state`` ``[7]`` (every group valid)."""
    s = np.asarray(state, dtype=np.float64)
    v = np.zeros(REPORT_DIM)
    v[[F_X, F_Y, F_HEADING, F_LENGTH, F_WIDTH]] = s[[X, Y, HEADING, LENGTH, WIDTH]]
    v[F_SPEED], v[F_TYPE] = np.hypot(s[VX], s[VY]), float(agent_type)
    v[[F_VALID, R_VELOCITY_VALID, R_SIZE_VALID]] = 1.0
    return v


def draw_report(state: np.ndarray, agent_type: int, cfg: ReportConfig, rng: np.random.Generator,
                can_miss: bool = True) -> np.ndarray:
    """What the monitor reports of an agent in ``state`` ``[7]``: a draw of the report model
    (``NO_REPORT`` on a miss). The same count of random numbers is drawn whatever the model, so
    that changing it leaves every other draw of a stream as it was."""
    u = rng.random()
    e = rng.normal(0.0, 1.0, 6)  # x, y, heading, speed, length, width
    if can_miss and u < cfg.miss_prob:
        return NO_REPORT.copy()
    v = exact_report(state, agent_type)
    if cfg.model == "exact":
        return v
    v[F_X] += cfg.position_std * e[0]
    v[F_Y] += cfg.position_std * e[1]
    if cfg.model == "position":
        v[[F_HEADING, F_SPEED, F_LENGTH, F_WIDTH, R_VELOCITY_VALID, R_SIZE_VALID]] = 0.0
        return v
    v[F_HEADING] = wrap_angle(v[F_HEADING] + cfg.heading_std * e[2])
    v[F_SPEED] = max(0.0, v[F_SPEED] + cfg.speed_std * e[3])
    v[F_LENGTH] *= max(0.2, 1.0 + cfg.size_std * e[4])  # never a non-positive size
    v[F_WIDTH] *= max(0.2, 1.0 + cfg.size_std * e[5])
    return v


def draw_reports(failures: list[Failure], cfg: ReportConfig,
                 rng: np.random.Generator) -> tuple[list[Failure], np.ndarray]:
    """The report ``[K, REPORT_DIM]`` of each failure, and the failures as they truly are: with
    ``false_report_prob`` a failure becomes a false report (``BRANCH_FALSE_REPORT``: nothing was
    missed, the report describes an agent at the monitor position that is not there)."""
    out, reports = [], np.zeros((len(failures), REPORT_DIM))
    for k, f in enumerate(failures):
        if rng.random() < cfg.false_report_prob:
            ghost = np.array(f.state, dtype=np.float64)
            ghost[[X, Y]] = f.monitor_xy
            f = Failure(BRANCH_FALSE_REPORT, f.monitor_xy, ghost, f.agent_type, -1)
            reports[k] = draw_report(ghost, f.agent_type, cfg, rng, can_miss=False)
        else:
            reports[k] = draw_report(f.state, f.agent_type, cfg, rng)
        out.append(f)
    return out, reports


# ---- what the rule checks make of a report -------------------------------------------------
def _lane_at(scene: Scene, xy: np.ndarray, cfg: UnknownFieldsConfig) -> tuple[np.ndarray, np.ndarray]:
    """Heading ``[M]`` and speed limit ``[M]`` of the lane nearest each point (NaN: none near)."""
    from sparq.planning.lanegraph import lane_graph

    m = scene.map
    if not m.num_lanes:
        return np.full(len(xy), np.nan), np.full(len(xy), np.nan)
    match = lane_graph(m).index.lookup(xy, max_offset=cfg.lane_snap_distance, require_inside=False)
    ok = match.lane >= 0
    limit = np.where(ok, m.lane_speed_limit[np.where(ok, match.lane, 0)], np.nan)
    return np.where(ok, match.heading, np.nan), limit


def report_states(report: np.ndarray, scene: Scene, cfg: UnknownFieldsConfig,
                  draws: int | None = None, rng: np.random.Generator | None = None,
                  noise: ReportConfig | None = None) -> np.ndarray:
    """Agent states ``[M, 7]`` a valid report stands for: ``draws=None`` the point estimate
    (``M = 1``; unknown fields at the middle of their ranges); else ``draws`` samples of the
    report model's error given the report (``noise``) with unknown fields drawn uniformly."""
    r = as_report(report)
    M = 1 if draws is None else int(draws)
    require(M >= 1, "draws", f"must be >= 1, got {draws}")
    xy = np.repeat(r[None, [F_X, F_Y]], M, axis=0)
    mid = draws is None
    model = "exact" if noise is None else noise.model

    def pick(lo_hi: tuple[float, float], size: int) -> np.ndarray:
        lo, hi = lo_hi
        return np.full(size, 0.5 * (lo + hi)) if mid else rng.uniform(lo, hi, size)

    if not mid and model != "exact":
        xy = xy + noise.position_std * rng.normal(0.0, 1.0, (M, 2))
    if r[R_VELOCITY_VALID] >= 0.5:
        heading, speed = np.full(M, r[F_HEADING]), np.full(M, r[F_SPEED])
        if not mid and model == "noisy":
            heading = heading + noise.heading_std * rng.normal(0.0, 1.0, M)
            speed = np.maximum(0.0, speed + noise.speed_std * rng.normal(0.0, 1.0, M))
    else:
        lane_heading, limit = _lane_at(scene, xy, cfg)
        ego = scene.ego[-1]
        heading = np.where(np.isnan(lane_heading), ego[HEADING], lane_heading)
        factor, off = pick(cfg.speed_factor, M), pick(cfg.off_lane_speed, M)
        speed = np.where(np.isnan(limit), off, factor * np.nan_to_num(limit))
    if r[R_SIZE_VALID] >= 0.5:
        length, width = np.full(M, r[F_LENGTH]), np.full(M, r[F_WIDTH])
        if not mid and model == "noisy":
            length = length * np.maximum(0.2, 1.0 + noise.size_std * rng.normal(0.0, 1.0, M))
            width = width * np.maximum(0.2, 1.0 + noise.size_std * rng.normal(0.0, 1.0, M))
    else:
        length, width = pick(cfg.length, M), pick(cfg.width, M)
    return np.stack([xy[:, 0], xy[:, 1], heading, speed * np.cos(heading), speed * np.sin(heading),
                     length, width], axis=1)


def report_state(report: np.ndarray, scene: Scene | None = None,
                 unknown: UnknownFieldsConfig | None = None) -> np.ndarray:
    """The agent state ``[7]`` (x, y, heading, vx, vy, length, width) a report describes, its
    unknown fields (a position-only report: needs ``scene`` and ``unknown``) as
    :func:`report_states` assumes them."""
    r = as_report(report)
    if r[R_VELOCITY_VALID] >= 0.5 and r[R_SIZE_VALID] >= 0.5:
        h, v = r[F_HEADING], r[F_SPEED]
        return np.array([r[F_X], r[F_Y], h, v * np.cos(h), v * np.sin(h), r[F_LENGTH], r[F_WIDTH]])
    if scene is None or unknown is None:
        raise ValueError("report: a report with unknown fields (velocity_valid or size_valid = 0) needs the scene and "
                         "failure.report.unknown to stand for an agent state")
    return report_states(r, scene, unknown)[0]


def complete_report(report: np.ndarray | None, scene: Scene, unknown: UnknownFieldsConfig) -> np.ndarray:
    """The report ``[REPORT_DIM]`` with every field known: its unknown fields as the rule check
    assumes them (:func:`report_state`); what a method that needs a full state (a reachable
    tube) reads. No report stays ``NO_REPORT``."""
    if not _has_report(report):
        return NO_REPORT.copy()
    r = as_report(report)
    return exact_report(report_state(r, scene, unknown), int(r[F_TYPE]))


def _has_report(report: np.ndarray | None) -> bool:
    return report is not None and float(np.asarray(report).reshape(-1)[F_VALID]) >= 0.5


def rule_check_labels(labeller: Labeller, report: np.ndarray | None,
                      unknown: UnknownFieldsConfig | None = None) -> PlanLabels:
    """The rule check on the report (SPEC 11): the labels of the labeller's plans on its
    (perceived) scene plus the reported agent, its state taken as the report says (unknown
    fields as ``unknown`` assumes them) and predicted like any agent; no report (None or
    valid = 0): the labels of the perceived scene. With exact reports and predicted futures this
    is the dataset's label function."""
    if not _has_report(report):
        return labeller.labels()
    r = as_report(report)
    return labeller.with_agent(report_state(r, labeller.scene, unknown), int(r[F_TYPE]))


@dataclass(frozen=True)
class MonteCarloConfig:
    """The Monte-Carlo rule check: ``draws`` agents from the report model given the report, a
    plan's class the worst of their classes (``quantile: null``) or that quantile of them."""

    draws: Positive[int]
    quantile: Probability | None = None


def monte_carlo_rule_check(labeller: Labeller, report: np.ndarray | None, noise: ReportConfig,
                           mc: MonteCarloConfig,
                           rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Classes ``[N]``, mean rewards ``[N]`` (the ranking a repair uses) and the share of draws
    that make each plan Critical ``[N]``, of the Monte-Carlo rule check (see
    :class:`MonteCarloConfig`). No report: the perceived scene's labels."""
    if not _has_report(report):
        lab = labeller.labels()
        cls = lab.cls.astype(np.int64)
        return cls, lab.reward.astype(np.float64), (cls == CRITICAL).astype(np.float64)
    r = as_report(report)
    states = report_states(r, labeller.scene, noise.unknown, draws=mc.draws, rng=rng, noise=noise)
    batch = labeller.with_agents(states, np.full(len(states), int(r[F_TYPE])))
    cls = np.asarray(batch.cls, np.int64)  # [K, N]
    if mc.quantile is None:
        out = cls.max(axis=0)
    else:
        out = np.quantile(cls, mc.quantile, axis=0, method="higher").astype(np.int64)
    return out, np.asarray(batch.reward, np.float64).mean(axis=0), (cls == CRITICAL).mean(axis=0)
