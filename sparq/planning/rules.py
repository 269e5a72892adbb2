"""Robustness of the seven rules of the rule hierarchy (SPEC section 6.1), vectorised.

Each rule maps a plan to a robustness ``rho`` (> 0 satisfied, <= 0 violated) in its own unit,
clipped to ``[-clip, clip]`` (the clip is part of the definition). Rules, most important first
(:data:`RULE_NAMES`):

1. ``collision`` (m): min over the 50 plan steps and the agents of the exact signed distance
   between the ego's box and the agent's box (positive: gap, negative: penetration depth). No
   circle cover is needed: the exact distance of two oriented boxes (separating-axis test for
   overlap, corner-to-box distances for the gap) is cheaper than a cover that errs by <= 0.2 m
   (10 circles for a car, 42 for a truck) and has no error. With ``ignore_rear_end`` a contact
   in which the agent runs into the ego from behind -- at the first contact step the agent's
   centre is behind the ego's rear edge (ego frame at that step), the headings differ by less
   than ``rear_end_max_heading_diff`` and the agent is in the ego's path (its centre's lateral
   offset in the ego frame is at most ``rear_end_max_lateral_offset``) -- does not count: that
   agent is then judged on the steps before its first contact only. A contact that the ego causes
   by moving sideways in front of a faster agent coming from behind (a cut-in: the agent is then
   beside the ego's axis) counts.
2. ``offroad`` (m): min over steps and the ego's 4 footprint corners of the drivable-area margin
   (:class:`~sparq.scene.geometry.DrivableArea` raster, positive inside).
3. ``traffic_light`` (m): for every route lane whose light is red at some plan step and whose
   stop line (the lane's end, SPEC 2) the ego's front bumper had not reached at t0: min over the
   red steps of (stop-line arc length - front-bumper arc length) along the route; the front
   bumper's arc length is the centre's plus ``length/2 * cos(heading - route heading)``. Yellow is
   treated like green unless ``yellow_is_red``; unknown is never enforced. No such light: clip.
4. ``speed_limit`` (m/s): min over steps of (limit + tolerance - speed), where the limit is that
   of the *route lane at the ego's projected arc length* (the lane the route puts under the ego;
   consistent with the other route rules and well defined off the lane graph).
5. ``progression`` (m): arc length along the route at the horizon minus at t0, minus
   ``factor * limit(route lane at t0) * horizon``.
6. ``route_centerline_distance`` (m): min over steps of (tolerance - |lateral offset|).
7. ``route_alignment`` (rad): min over steps with speed > ``alignment_min_speed`` of
   (tolerance - |heading - route heading|); clip when no step is that fast.

Route geometry: the route's lanes joined into one polyline, extended straight by
``route.extension`` m beyond both ends. The route heading at a foot point is interpolated between
vertex tangents, so points whose nearest point is a vertex (outside a bend) get one well-defined
heading whichever adjacent segment holds it. Points are projected exactly with a grid search
(:class:`~sparq.scene.geometry.PolylineIndex`).

Rules 2-7 depend only on the map, the route, the lights and the plans, never on the agents:
:class:`MapRules` computes them once per (scene map, plans) for reuse across failures. Their
per-step terms are evaluated once per *distinct* plan state (:func:`distinct_states`: a tree's
plans share their first stage, ~16 instead of 256 states per stage-1 step) and gathered back, in
one compiled pass (:mod:`sparq.planning.map_rules_kernel`).
The drivable-area raster covers the plans' footprints (:func:`drivable_area_for`).

The collision rule is kept per agent (:func:`collision_per_agent`, ``[N, A]``) so that removing or
adding one agent costs one column, and each (plan, agent) value is computed independently of the
other agents. Its fast path never evaluates what cannot matter: agents whose centre stays
farther than ``clip`` plus both circumradii from the box of all plans' centres at every step are
dropped; the others go, pair by pair, to a compiled loop
(:mod:`sparq.planning.collision_kernel`) that skips every step whose centre-distance bound
cannot be the pair's minimum or a contact, and evaluates the steps that plans share (a tree's
plans below one stage-1 node, :class:`EgoFootprints`) once per group of plans.
:mod:`sparq.planning.reference` computes the same definitions with plain loops.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, fields

import numpy as np
from omegaconf import DictConfig

from sparq.config import ConfigError, NonNegative, Positive, read_config, require, setting
from sparq.planning.collision_kernel import AgentBoxes, CollisionSettings, EgoBoxes, box_distances, collision_pairs
from sparq.planning.map_rules_kernel import RouteArrays, TermSettings, state_terms, worst_over_steps
from sparq.planning.plans import PHEADING, PSPEED, PX, PY, Plans, check_finite
from sparq.scene.geometry import DrivableArea, PolylineIndex, route_polyline
from sparq.scene.model import LENGTH, LIGHT_RED, LIGHT_YELLOW, WIDTH, MapData, Scene, last_valid_step, wrap_angle

RULE_NAMES = ("collision", "offroad", "traffic_light", "speed_limit", "progression",
              "route_centerline_distance", "route_alignment")
NUM_RULES = len(RULE_NAMES)
(COLLISION, OFFROAD, TRAFFIC_LIGHT, SPEED_LIMIT, PROGRESSION, ROUTE_CENTERLINE_DISTANCE,
 ROUTE_ALIGNMENT) = range(NUM_RULES)
MAP_RULE_NAMES = RULE_NAMES[1:]  # the rules that do not depend on the agents


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------
# RuleConfig fields named otherwise than their YAML key (section.key); the others are the key.
_RENAMED = {"speed_limit.tolerance": "speed_tolerance", "progression.factor": "progression_factor",
            "progression.clip": "progression_clip", "route.extension": "route_extension",
            "route.extension_spacing": "route_extension_spacing"}
_RULE_SECTIONS = ("collision", "offroad", "traffic_light", "speed_limit", "progression", "route")
CONFIG_PATH = "planner.rules"  # where the entry points compose conf/planner/rules.yaml


# The YAML's layout with the bounds of its values (read by :func:`sparq.config.read_config`;
# :class:`RuleConfig` and :class:`sparq.planning.reward.RewardConfig` take their values from it).
@dataclass(frozen=True)
class _Collision:
    ignore_rear_end: bool
    rear_end_max_heading_diff: float = setting(gt=0.0, le=np.pi)  # rad
    rear_end_max_lateral_offset: NonNegative[float]  # m
    prune_slack: float = setting(ge=0.0, lt=1e-3)  # m


@dataclass(frozen=True)
class _Offroad:
    raster_resolution: float = setting(gt=0.0, le=1.0)  # m
    raster_margin: float
    raster_pad: NonNegative[float]  # m

    def __post_init__(self) -> None:
        require(self.raster_pad < 0.5 * self.raster_resolution, "raster_pad",
                f"must be in [0, raster_resolution / 2) m, got {self.raster_pad}")


@dataclass(frozen=True)
class _TrafficLight:
    yellow_is_red: bool


@dataclass(frozen=True)
class _SpeedLimit:
    tolerance: NonNegative[float]  # m/s


@dataclass(frozen=True)
class _Progression:
    factor: NonNegative[float]
    clip: Positive[float] | None  # m; null: the global clip


@dataclass(frozen=True)
class _Route:
    centerline_tolerance: Positive[float]  # m
    alignment_tolerance: Positive[float]  # rad
    alignment_min_speed: NonNegative[float]  # m/s
    extension: NonNegative[float]  # m
    extension_spacing: float = setting(gt=0.0, le=1.0)  # m (route vertices are <= 1 m apart)
    projection_cell: Positive[float]  # m


@dataclass(frozen=True)
class _Reward:
    base: float
    scales: dict[str, float]


@dataclass(frozen=True)
class _Classes:
    safe_above: float
    critical_below: float


@dataclass(frozen=True)
class RulesFile:
    """``conf/planner/rules.yaml`` as it is written."""

    clip: Positive[float]
    collision: _Collision
    offroad: _Offroad
    traffic_light: _TrafficLight
    speed_limit: _SpeedLimit
    progression: _Progression
    route: _Route
    reward: _Reward
    classes: _Classes

    def __post_init__(self) -> None:
        require(self.offroad.raster_margin >= self.clip, "offroad.raster_margin",
                f"must be >= clip ({self.clip}) so that margins inside the raster saturate, "
                f"got {self.offroad.raster_margin}")

    @staticmethod
    def read(conf: DictConfig | dict) -> RulesFile:
        return read_config(RulesFile, conf, CONFIG_PATH)


def with_rules_path(build):
    """``build()``, with the key of a :class:`ConfigError` it raises prefixed by ``planner.rules``."""
    try:
        return build()
    except ConfigError as e:
        if e.key is None or e.key.startswith(CONFIG_PATH + "."):
            raise
        raise ConfigError(e.problem, key=f"{CONFIG_PATH}.{e.key}") from None


@dataclass(frozen=True)
class RuleConfig:
    """Settings of the rules; defaults in ``conf/planner/rules.yaml`` (see its comments)."""

    clip: float
    ignore_rear_end: bool
    rear_end_max_heading_diff: float
    rear_end_max_lateral_offset: float
    prune_slack: float
    raster_resolution: float
    raster_margin: float
    raster_pad: float
    yellow_is_red: bool
    speed_tolerance: float
    progression_factor: float
    progression_clip: float | None
    centerline_tolerance: float
    alignment_tolerance: float
    alignment_min_speed: float
    route_extension: float
    route_extension_spacing: float
    projection_cell: float

    @classmethod
    def from_conf(cls, conf: DictConfig | dict) -> RuleConfig:
        """Build from ``load_conf("planner/rules")`` (see :func:`read_config`; the bounds are
        those of :class:`RulesFile`)."""
        f = RulesFile.read(conf)
        return cls(clip=f.clip, **{_RENAMED.get(f"{s}.{k.name}", k.name): getattr(getattr(f, s), k.name)
                                   for s in _RULE_SECTIONS for k in fields(getattr(f, s))})

    def rule_clips(self) -> np.ndarray:
        """``[7]`` the clip bound of each rule (``RULE_NAMES`` order): ``clip``, except
        ``progression.clip`` where set."""
        out = np.full(NUM_RULES, self.clip)
        if self.progression_clip is not None:
            out[PROGRESSION] = self.progression_clip
        return out


# ---------------------------------------------------------------------------------------------
# collision
# ---------------------------------------------------------------------------------------------
def box_signed_distance(p: np.ndarray, c: np.ndarray, s: np.ndarray, hl, hw,
                        q: np.ndarray, cq: np.ndarray, sq: np.ndarray, ql, qw) -> np.ndarray:
    """Exact signed distance between oriented boxes (broadcast over leading dimensions).

    Box A: centre ``p [..., 2]``, heading cosine/sine ``c, s``, half length/width ``hl, hw``;
    box B likewise. Positive: the gap between them (attained at a corner of one of them);
    negative: minus the penetration depth (the smallest translation that separates them, along
    one of the four edge normals).
    """
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    args = np.broadcast_arrays(p[..., 0], p[..., 1], c, s, hl, hw, q[..., 0], q[..., 1], cq, sq, ql, qw)
    flat = [np.ascontiguousarray(a, dtype=np.float64).ravel() for a in args]
    return box_distances(*flat).reshape(args[0].shape)


@dataclass(frozen=True, eq=False)
class EgoFootprints:
    """The ego's box along every valid plan at the evaluated steps (1..T), for the collision rule.

    Plans that share their first steps (a tree's plans below one stage-1 node) are split at step
    ``split``: over steps ``[0, split)`` every plan of group ``group[n]`` equals the group's
    representative plan ``reps[group[n]]``; ``split`` minimises the number of evaluated track
    steps (0 when the plans share nothing). The collision rule evaluates the shared steps once
    per group and each plan's own steps knowing the group's result.
    """

    xy: np.ndarray  # [N, T, 2] box centres
    heading: np.ndarray  # [N, T]
    cos: np.ndarray  # [N, T]
    sin: np.ndarray  # [N, T]
    half_length: float
    half_width: float
    step_lo: np.ndarray  # [T, 2] bounding box of the centres over the plans, per step
    step_hi: np.ndarray  # [T, 2]
    split: int
    group: np.ndarray  # [N] prefix group of each plan
    reps: np.ndarray  # [G] the plan that represents each group over the shared steps

    @classmethod
    def from_traj(cls, traj: np.ndarray, length: float, width: float) -> EgoFootprints:
        """From plan trajectories ``[N, T+1, 6]`` (step 0 = t0 is not evaluated)."""
        traj = np.asarray(traj, dtype=np.float64)
        xy = np.ascontiguousarray(traj[:, 1:, PX:PY + 1])
        h = np.ascontiguousarray(traj[:, 1:, PHEADING])
        N, T = h.shape
        if N:
            lo, hi = xy.min(axis=0), xy.max(axis=0)
        else:
            lo = hi = np.zeros((T, 2))
        split, group = _prefix_split(traj[:, 1:])
        reps = np.flatnonzero(np.concatenate([[True], group[1:] != group[:-1]])) if N else np.zeros(0, np.int64)
        return cls(xy=xy, heading=h, cos=np.cos(h), sin=np.sin(h), half_length=0.5 * float(length),
                   half_width=0.5 * float(width), step_lo=lo, step_hi=hi, split=split, group=group,
                   reps=reps.astype(np.int64))

    def boxes(self) -> EgoBoxes:
        """The footprints as the compiled pair loop takes them."""
        return EgoBoxes(self.xy, self.cos, self.sin, self.heading, self.half_length, self.half_width, self.split,
                        self.group, self.reps)

    @property
    def num_plans(self) -> int:
        return self.xy.shape[0]

    @property
    def num_steps(self) -> int:
        return self.xy.shape[1]


def _prefix_split(steps: np.ndarray) -> tuple[int, np.ndarray]:
    """``(split, group [N])`` for plan steps ``[N, T, 6]``: plans in one group are equal (x, y,
    heading) to the group's first plan at the steps before ``split``; ``split`` minimises
    ``groups * split + N * (T - split)`` (ties: the smaller split)."""
    N, T = steps.shape[:2]
    if N < 2 or T == 0:
        return 0, np.zeros(N, np.int64) if N < 2 else np.arange(N)
    same = np.ones((N - 1, T), bool)
    for c in (PX, PY, PHEADING):
        same &= steps[1:, :, c] == steps[:-1, :, c]
    shared = np.where(same.all(axis=1), T, np.argmin(same, axis=1))  # leading steps equal to the previous plan
    best, split = N * T, 0
    for tau in np.unique(shared[shared > 0]):
        cost = (1 + int(np.count_nonzero(shared < tau))) * tau + N * (T - tau)
        if cost < best:
            best, split = cost, int(tau)
    group = np.concatenate([[0], np.cumsum(shared < split)]) if split else np.arange(N)
    return split, group.astype(np.int64)


def collision_per_agent(ego: EgoFootprints, futures: np.ndarray, sizes: np.ndarray,
                        cfg: RuleConfig, active: np.ndarray | None = None) -> np.ndarray:
    """Collision robustness ``[N, A]`` of every plan against every agent (clipped).

    ``futures [A, T, 3]`` (x, y, heading at the plan steps), ``sizes [A, 2]`` (length, width);
    inactive agents (``active == False``) get ``clip``. The rule's value is the min over agents.
    Each (plan, agent) value is computed independently of the other agents: agents that stay
    farther than ``clip`` plus both circumradii from the box of all plans' centres at every step
    are dropped, the others go to the compiled per-pair loop
    (:func:`~sparq.planning.collision_kernel.collision_pairs`).
    """
    N, T = ego.num_plans, ego.num_steps
    futures = np.asarray(futures, dtype=np.float64)
    A = futures.shape[0]
    clip = cfg.clip
    out = np.full((N, A), clip)
    if A == 0 or N == 0:
        return out
    if futures.shape[1:] != (T, 3):
        raise ValueError(f"futures: expected shape [A, {T}, 3] (the plans' steps), got {futures.shape}")
    sizes = np.asarray(sizes, dtype=np.float64).reshape(A, 2)
    act = np.ones(A, bool) if active is None else np.asarray(active, bool)
    act = act & (sizes[:, 0] > 0) & (sizes[:, 1] > 0)
    ego_reach = float(np.hypot(ego.half_length, ego.half_width))
    # Agents within reach of some plan at some step: bounding circles against the per-step box
    # of all plans' centres.
    q = futures[..., :2]
    g = np.maximum(np.maximum(ego.step_lo[None] - q, q - ego.step_hi[None]), 0.0)  # [A, T, 2]
    reach = ego_reach + 0.5 * np.hypot(sizes[:, 0], sizes[:, 1])  # [A]
    near = ((g[..., 0] ** 2 + g[..., 1] ** 2 < (clip + reach[:, None]) ** 2).any(axis=1)) & act
    agents = np.flatnonzero(near)
    if len(agents) == 0:
        return out
    fut = futures[agents]
    boxes = AgentBoxes(np.ascontiguousarray(fut[..., :2]), np.cos(fut[..., 2]), np.sin(fut[..., 2]),
                       np.ascontiguousarray(fut[..., 2]), 0.5 * sizes[agents, 0], 0.5 * sizes[agents, 1], reach[agents])
    settings = CollisionSettings(float(clip), float(cfg.prune_slack), bool(cfg.ignore_rear_end),
                                 float(cfg.rear_end_max_heading_diff), float(cfg.rear_end_max_lateral_offset))
    value = collision_pairs(ego.boxes(), boxes, settings)
    out[:, agents] = np.clip(value, -clip, clip)  # inf (nothing within reach) -> clip
    return out



def is_rear_end(ego_xy: np.ndarray, ego_heading: np.ndarray, ego_half_length, agent_xy: np.ndarray,
                agent_heading: np.ndarray, cfg: RuleConfig, behind: str = "rear_edge") -> np.ndarray:
    """Whether a contact at these poses is a rear-end (broadcast over leading dimensions): the
    agent's centre behind the ego's rear edge (``behind="rear_edge"``, the first-contact rule) or
    behind the ego's centre (``behind="centre"``, for an overlap whose start is not known), within
    ``rear_end_max_lateral_offset`` of the ego's axis, headings within ``rear_end_max_heading_diff``."""
    ego_xy, agent_xy = np.asarray(ego_xy, np.float64), np.asarray(agent_xy, np.float64)
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    dx, dy = agent_xy[..., 0] - ego_xy[..., 0], agent_xy[..., 1] - ego_xy[..., 1]
    along, beside = c * dx + s * dy, c * dy - s * dx
    limit = -np.asarray(ego_half_length, np.float64) if behind == "rear_edge" else 0.0
    return ((along < limit) & (np.abs(beside) <= cfg.rear_end_max_lateral_offset)
            & (np.abs(wrap_angle(np.asarray(agent_heading) - ego_heading)) < cfg.rear_end_max_heading_diff))


def overlaps_waived(ego: np.ndarray, agents: np.ndarray, valid: np.ndarray, cfg: RuleConfig) -> np.ndarray:
    """``[A]`` whether each agent overlaps the ego at the last step of ``ego [H, 7]`` /
    ``agents [A, H, 7]`` (``valid [A, H]``) in an overlap that began as a rear-end. The overlap's
    start is the first step of the run of overlapping steps that ends at the last one; where it
    began inside these steps the first-contact rule decides (centre behind the ego's rear edge);
    where it covers all of them its start is unknown and the geometry at the first step decides
    with the centre behind the ego's centre (a follower that ran into the ego keeps its centre
    behind the ego's; one that the ego cut in front of is beside it). Without
    ``ignore_rear_end`` nothing is waived."""
    agents, valid = np.asarray(agents, np.float64), np.asarray(valid, bool)
    A, H = valid.shape
    out = np.zeros(A, bool)
    if A == 0 or H == 0 or not cfg.ignore_rear_end:
        return out
    hl, hw = 0.5 * ego[:, LENGTH], 0.5 * ego[:, WIDTH]
    reach = np.hypot(hl, hw)[None] + 0.5 * np.hypot(agents[..., LENGTH], agents[..., WIDTH])
    near = valid & (np.hypot(agents[..., 0] - ego[None, :, 0], agents[..., 1] - ego[None, :, 1]) <= reach)
    rows = np.flatnonzero(near[:, -1])
    if len(rows) == 0:
        return out
    ag, eg = agents[rows], np.broadcast_to(ego[None], (len(rows), H, ego.shape[-1]))
    d = box_signed_distance(eg[..., :2], np.cos(eg[..., 2]), np.sin(eg[..., 2]), 0.5 * eg[..., LENGTH],
                            0.5 * eg[..., WIDTH], ag[..., :2], np.cos(ag[..., 2]), np.sin(ag[..., 2]),
                            0.5 * ag[..., LENGTH], 0.5 * ag[..., WIDTH])
    over = near[rows] & (d <= 0.0)  # [R, H]
    # the start of the trailing run of overlapping steps
    run = np.cumprod(over[:, ::-1], axis=1).sum(axis=1)  # [R] length of the run ending at the last step
    start = H - run
    k = np.minimum(start, H - 1)
    i = np.arange(len(rows))
    seen = (start > 0) & valid[rows, np.maximum(start - 1, 0)]  # a free step before it: the start is known
    strict = is_rear_end(eg[i, k, :2], eg[i, k, 2], hl[k], ag[i, k, :2], ag[i, k, 2], cfg, "rear_edge")
    loose = is_rear_end(eg[i, k, :2], eg[i, k, 2], hl[k], ag[i, k, :2], ag[i, k, 2], cfg, "centre")
    out[rows] = (run > 0) & np.where(seen, strict, loose)
    return out


def collision_after_overlap(traj: np.ndarray, ego_size: tuple[float, float], future: np.ndarray,
                            size: np.ndarray, cfg: RuleConfig) -> np.ndarray:
    """``[N]`` collision robustness (clipped) of the plans ``traj [N, T+1, 6]`` against an agent
    (``future [T, 3]``, ``size [2]``) whose overlap with the ego at t0 is a waived rear-end
    (:func:`overlaps_waived`): the waiver lasts while the overlap does, so the steps of the
    plan's first overlapping run do not count; a later contact is judged by the first-contact
    rule as any other (a rear-end again: only the steps before it count)."""
    traj, future = np.asarray(traj, np.float64), np.asarray(future, np.float64)
    N, T = traj.shape[0], traj.shape[1] - 1
    clip = cfg.clip
    if N == 0:
        return np.zeros(0)
    ex, ey, eh = traj[:, 1:, PX], traj[:, 1:, PY], traj[:, 1:, PHEADING]
    ax, ay, ah = (np.broadcast_to(future[None, :, k], (N, T)) for k in range(3))
    el, ew = ego_size
    d = box_signed_distance(np.stack([ex, ey], -1), np.cos(eh), np.sin(eh), 0.5 * el, 0.5 * ew,
                            np.stack([ax, ay], -1), np.cos(ah), np.sin(ah), 0.5 * float(size[0]), 0.5 * float(size[1]))
    over = d <= 0.0
    t = np.arange(T)[None]
    first_free = np.where((~over).any(axis=1), np.argmax(~over, axis=1), T)[:, None]
    after = t >= first_free
    contact = over & after
    has = contact.any(axis=1)
    k = np.argmax(contact, axis=1)
    n = np.arange(N)
    rear = has & is_rear_end(np.stack([ex[n, k], ey[n, k]], -1), eh[n, k], 0.5 * el,
                             np.stack([ax[n, k], ay[n, k]], -1), ah[n, k], cfg, "rear_edge")
    end = np.where(rear, k, T)[:, None]
    value = np.where(after & (t < end), d, np.inf).min(axis=1)
    return np.clip(value, -clip, clip)

# ---------------------------------------------------------------------------------------------
# route geometry
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RouteFrame:
    """The ego route as one extended polyline with arc length measured from the route start."""

    poly: np.ndarray  # [P, 2] vertices, including the straight extensions
    cum: np.ndarray  # [P] arc length of each vertex, 0 at the route start (negative before it)
    vertex_heading: np.ndarray  # [P] tangent heading at each vertex (mean of adjacent segments)
    lanes: np.ndarray  # [R] route lane indices
    lane_start_s: np.ndarray  # [R] arc length where each route lane starts
    lane_end_s: np.ndarray  # [R] arc length of each route lane's last point (its stop line)
    speed_limit: np.ndarray  # [R] m/s
    index: PolylineIndex
    seg_ds: np.ndarray  # [P-1] arc length of each segment
    seg_dheading: np.ndarray  # [P-1] heading change along each segment (the shorter way round)

    @classmethod
    def build(cls, m: MapData, route: np.ndarray, cfg: RuleConfig) -> RouteFrame:
        route = np.asarray(route, np.int64)
        if len(route) == 0:
            raise ValueError("the scene's route is empty: the route rules need at least one lane")
        joined = route_polyline(m, route)
        core, first_idx, last_idx = joined.points, joined.first_vertex, joined.last_vertex
        seg = np.linalg.norm(np.diff(core, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        remap = np.cumsum(keep) - 1
        core = core[keep]
        first_idx, last_idx = remap[first_idx], remap[last_idx]
        if len(core) < 2:
            raise ValueError("the scene's route has fewer than two distinct points")
        cum_core = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(core, axis=0), axis=1))])
        k = int(np.ceil(cfg.route_extension / cfg.route_extension_spacing)) if cfg.route_extension > 0 else 0
        step = np.arange(1, k + 1) * (cfg.route_extension / max(k, 1))
        d0 = core[1] - core[0]
        d0 /= np.linalg.norm(d0)
        d1 = core[-1] - core[-2]
        d1 /= np.linalg.norm(d1)
        before = core[0] - step[::-1, None] * d0
        after = core[-1] + step[:, None] * d1
        poly = np.concatenate([before, core, after], axis=0)
        cum = np.concatenate([-step[::-1], cum_core, cum_core[-1] + step])
        sh = np.arctan2(np.diff(poly[:, 1]), np.diff(poly[:, 0]))
        b = np.concatenate([[sh[0]], sh])
        a = np.concatenate([sh, [sh[-1]]])
        vh = np.arctan2(np.sin(a) + np.sin(b), np.cos(a) + np.cos(b))
        return cls(poly=poly, cum=cum, vertex_heading=vh, lanes=route,
                   lane_start_s=cum_core[first_idx], lane_end_s=cum_core[last_idx],
                   speed_limit=np.asarray(m.lane_speed_limit)[route],
                   index=PolylineIndex(poly, cell=cfg.projection_cell),
                   seg_ds=np.diff(cum), seg_dheading=wrap_angle(np.diff(vh)))

    def arrays(self) -> RouteArrays:
        """The route as the compiled map-rule terms take it."""
        return RouteArrays(self.index.grid, self.cum, self.seg_ds, self.vertex_heading, self.seg_dheading,
                           self.lane_start_s, np.asarray(self.speed_limit, np.float64))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arc length, signed lateral offset (left positive) and route heading of points ``[..., 2]``."""
        pts = np.asarray(points, dtype=np.float64)
        segment, t, d = self.index.foot(pts.reshape(-1, 2))
        return self.from_foot(segment, t, d, pts.shape[:-1])

    def from_foot(self, segment: np.ndarray, t: np.ndarray, d: np.ndarray,
                  shape: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, d, heading) from a foot point given as segment index and position ``t`` on it."""
        s = self.cum[segment] + t * self.seg_ds[segment]
        heading = wrap_angle(self.vertex_heading[segment] + self.seg_dheading[segment] * t)
        return s.reshape(shape), np.asarray(d).reshape(shape), heading.reshape(shape)


_ROUTES: weakref.WeakKeyDictionary[MapData, dict] = weakref.WeakKeyDictionary()
_AREAS: weakref.WeakKeyDictionary[MapData, list] = weakref.WeakKeyDictionary()


def route_frame(scene: Scene, cfg: RuleConfig) -> RouteFrame:
    """The memoised :class:`RouteFrame` of the scene's route on its map."""
    per_map = _ROUTES.setdefault(scene.map, {})
    key = (tuple(int(r) for r in scene.route), cfg.route_extension, cfg.route_extension_spacing,
           cfg.projection_cell)
    rf = per_map.get(key)
    if rf is None:
        rf = per_map[key] = RouteFrame.build(scene.map, scene.route, cfg)
    return rf


def drivable_area_for(m: MapData, traj: np.ndarray, length: float, width: float,
                      cfg: RuleConfig) -> DrivableArea:
    """A drivable-area raster of map ``m`` covering every footprint of ``traj [N, T+1, 6]`` with
    ``raster_margin`` to spare; memoised per map (a cached raster that already covers is reused).

    The margin is read at footprint corners (within half the diagonal of a centre); a cell's
    clipped value depends on the map within ``clip`` of it (``raster_margin >= clip``) and the
    bilinear look-up reads cells up to 1.5 cells from the point, so two more cells are added.
    Rasters are snapped to the map's global grid (:meth:`DrivableArea.covering`), hence a cached
    raster gives the same margins as a fresh one: labels do not depend on what was labelled before.
    """
    x, y = traj[..., PX], traj[..., PY]
    reach = 0.5 * float(np.hypot(length, width)) + cfg.raster_margin + 2 * cfg.raster_resolution
    lo = np.array([x.min(), y.min()]) - reach
    hi = np.array([x.max(), y.max()]) + reach
    for area in _AREAS.get(m, []):
        if (area.resolution == cfg.raster_resolution and area.clip == cfg.clip and area.pad == cfg.raster_pad
                and np.all(area.lo <= lo) and np.all(area.hi >= hi)):
            return area
    area = DrivableArea.covering(m, lo, hi, resolution=cfg.raster_resolution, clip=cfg.clip, pad=cfg.raster_pad)
    cached = _AREAS.setdefault(m, [])
    cached.append(area)
    del cached[:-4]  # keep the few most recent rasters per map
    return area


def distinct_states(traj: np.ndarray, columns: slice = slice(PX, PSPEED + 1)) -> tuple[np.ndarray, np.ndarray]:
    """Deduplication of the plan steps that repeat the previous plan's: ``(new [N, T+1] bool,
    index [N, T+1])``, where ``traj[new]`` are the distinct states (in C order) and
    ``traj[new][index] == traj`` on ``columns``.

    A step repeats when the plan equals the previous plan (on ``columns``) at this and every
    earlier step: the shared prefix of a tree's plans (all plans below one stage-1 node share its
    25 steps, so a 16 x 16 tree has ~16 instead of 256 distinct states per stage-1 step). Point
    look-ups (route projection, drivable margin) are then done once per distinct state and
    gathered back, which is exact; plans that share nothing are simply all distinct.
    """
    N, T1 = traj.shape[:2]
    new = np.ones((N, T1), bool)
    if N > 1:
        same = np.ones((N - 1, T1), bool)  # [N-1, T+1]
        for c in range(traj.shape[2])[columns]:
            same &= traj[1:, :, c] == traj[:-1, :, c]
        shared = np.where(same.all(axis=1), T1, np.argmin(same, axis=1))  # leading equal steps
        new[1:] = np.arange(T1)[None, :] >= shared[:, None]
    first = np.cumsum(new.ravel()).reshape(N, T1) - 1  # index of each new state, C order
    return new, np.maximum.accumulate(np.where(new, first, -1), axis=0)


# ---------------------------------------------------------------------------------------------
# map rules
# ---------------------------------------------------------------------------------------------
def front_arc_length(s: np.ndarray, heading: np.ndarray, route_heading: np.ndarray, length: float) -> np.ndarray:
    """Arc length of the ego's front bumper along the route: the centre's arc length plus the
    half length projected on the route tangent (exact on straight routes, first order on bends)."""
    return s + 0.5 * length * np.cos(heading - route_heading)


def red_route_lights(scene: Scene, rf: RouteFrame, cfg: RuleConfig) -> list[tuple[float, np.ndarray]]:
    """``(stop-line arc length, [T] bool enforced-at-step)`` for each lit route lane that is red
    (or yellow, with ``yellow_is_red``) at some plan step 1..T."""
    out = []
    if len(scene.light_lane) == 0:
        return out
    states = scene.light_state[:, 1:]
    bad = states == LIGHT_RED
    if cfg.yellow_is_red:
        bad = bad | (states == LIGHT_YELLOW)
    for k, lane in enumerate(rf.lanes):
        rows = np.flatnonzero(scene.light_lane == lane)
        if len(rows) == 0:
            continue
        enforced = bad[rows].any(axis=0)
        if enforced.any():
            out.append((float(rf.lane_end_s[k]), enforced))
    return out


@dataclass(frozen=True, eq=False)
class MapRules:
    """Robustness of the map rules (2..7) for the valid plans of one scene, computed once."""

    robustness: np.ndarray  # [N_valid, 6] in MAP_RULE_NAMES order, clipped
    drivable: DrivableArea
    route: RouteFrame

    @classmethod
    def compute(cls, scene: Scene, traj: np.ndarray, cfg: RuleConfig,
                drivable: DrivableArea | None = None) -> MapRules:
        """``traj [N, T+1, 6]``: the (valid) plans in the scene's frame."""
        traj = np.asarray(traj, dtype=np.float64)
        check_finite(traj)
        N, T1 = traj.shape[:2]
        T = T1 - 1
        clip = cfg.clip
        length, width = float(scene.ego[-1, LENGTH]), float(scene.ego[-1, WIDTH])
        rf = route_frame(scene, cfg)
        rho = np.full((N, len(MAP_RULE_NAMES)), clip)
        if N == 0:
            area = drivable if drivable is not None else DrivableArea(scene.map, radius=1.0, clip=clip, pad=cfg.raster_pad)
            return cls(rho, area, rf)
        area = drivable if drivable is not None else drivable_area_for(scene.map, traj, length, width, cfg)
        # Every per-step term is computed once per distinct state (plans share their prefixes,
        # see distinct_states) and gathered back for the min over steps.
        new, index = distinct_states(traj)
        states = traj[new]
        xy, heading, speed = states[:, PX:PY + 1], states[:, PHEADING], states[:, PSPEED]
        # route projection, speed limit and the per-step terms of each state, then the worst
        # step of each plan (compiled: sparq.planning.map_rules_kernel)
        s, rh, limit, terms = state_terms(
            np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]), np.ascontiguousarray(heading),
            np.ascontiguousarray(speed), rf.arrays(), area.raster,
            TermSettings(length, width, float(cfg.speed_tolerance), float(cfg.centerline_tolerance),
                         float(cfg.alignment_tolerance), float(cfg.alignment_min_speed)))
        worst = worst_over_steps(terms, index)  # [4, N] over the steps 1..T
        rho[:, OFFROAD - 1] = worst[0]
        rho[:, SPEED_LIMIT - 1] = worst[1]
        rho[:, ROUTE_CENTERLINE_DISTANCE - 1] = worst[2]
        rho[:, ROUTE_ALIGNMENT - 1] = worst[3]
        # progression
        horizon = T * float(scene.dt)
        first, last = index[:, 0], index[:, T]
        rho[:, PROGRESSION - 1] = s[last] - s[first] - cfg.progression_factor * limit[first] * horizon
        # traffic light
        lights = red_route_lights(scene, rf, cfg)
        if lights:
            s_front = front_arc_length(s, heading, rh, length)[index]  # [N, T+1]
            tl = np.full(N, np.inf)
            for s_stop, enforced in lights:
                ahead = s_front[:, 0] < s_stop  # not yet crossed at t0
                margin = np.where(enforced[None], s_stop - s_front[:, 1:], np.inf).min(axis=1)
                tl = np.minimum(tl, np.where(ahead, margin, np.inf))
            rho[:, TRAFFIC_LIGHT - 1] = tl
        bound = cfg.rule_clips()[1:]
        return cls(np.clip(rho, -bound, bound), area, rf)


# ---------------------------------------------------------------------------------------------
# all rules
# ---------------------------------------------------------------------------------------------
def agent_sizes(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """``[A, 2]`` (length, width) of each agent at its last valid history step, and ``[A]``
    whether the agent counts (valid at some history step)."""
    ag = scene.agents
    A, H = ag.shape[:2]
    if A == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    valid = scene.agents_valid
    st = ag[np.arange(A), last_valid_step(valid)]
    return st[:, [LENGTH, WIDTH]], valid.any(axis=1)


def rule_robustness(scene: Scene, plans: Plans | np.ndarray, futures: np.ndarray,
                    cfg: RuleConfig) -> np.ndarray:
    """``[N, 7]`` robustness of plans (a :class:`Plans` or a ``[N, T+1, 6]`` array, all rows
    evaluated) against the agents' predicted ``futures [A, T, 3]``."""
    traj = plans.traj if isinstance(plans, Plans) else np.asarray(plans, dtype=np.float64)
    ego = EgoFootprints.from_traj(traj, scene.ego[-1, LENGTH], scene.ego[-1, WIDTH])
    sizes, active = agent_sizes(scene)
    col = collision_per_agent(ego, futures, sizes, cfg, active)
    out = np.empty((traj.shape[0], NUM_RULES))
    out[:, COLLISION] = col.min(axis=1, initial=cfg.clip)
    out[:, 1:] = MapRules.compute(scene, traj, cfg).robustness
    return out


__all__ = [
    "RULE_NAMES", "NUM_RULES", "MAP_RULE_NAMES", "COLLISION", "OFFROAD", "TRAFFIC_LIGHT",
    "SPEED_LIMIT", "PROGRESSION", "ROUTE_CENTERLINE_DISTANCE", "ROUTE_ALIGNMENT", "RuleConfig",
    "EgoFootprints", "MapRules", "RouteFrame", "box_signed_distance", "collision_per_agent",
    "route_frame", "drivable_area_for", "distinct_states", "front_arc_length", "red_route_lights",
    "agent_sizes", "is_rear_end", "overlaps_waived", "collision_after_overlap",
    "rule_robustness",
]
