"""The ego's candidate plans: a two-stage trajectory tree (SPEC section 5).

Edges
    Every edge is a cubic Hermite polynomial in ``x(t)`` and ``y(t)`` over one stage
    (``stage_duration``, default 2.5 s) that matches position and velocity vector at both ends
    (flat outputs). Speed, heading, longitudinal/lateral acceleration and curvature follow in
    closed form from the polynomial's first and second derivatives (:func:`hermite_edges`):
    heading is the direction of the velocity, held where the velocity vanishes and turned by pi
    after a reversal (so that speed is *signed* and a reversing edge shows ``speed < 0``),
    longitudinal acceleration ``a . u`` and lateral acceleration ``u x a`` with ``u`` the heading
    unit vector, curvature ``lateral acceleration / speed^2``. An edge whose longitudinal target
    comes to a standstill at ``t_stop`` before the stage ends is the Hermite cubic over
    ``[0, t_stop]`` (on a straight lane exactly the constant-deceleration profile) followed by
    standing still.

Terminals of a node (the ego at t0, then every stage-1 child)
    The node's lane: for a stage-1 child built on a lane (a lane terminal or the comfortable
    stop) whose lateral offset is within half that lane's width, that lane (so that a plan keeps
    following the connector or successor it chose, even where lanes overlap); otherwise the
    best ``LaneIndex.lookup`` match of its position and heading (within half the lane width
    and ``lane_max_heading_error``; failing that within ``lane_fallback_max_offset``). For that lane and its left and right neighbours (where they
    exist) and every acceleration ``a`` of ``accelerations``: the longitudinal distance ``ds`` and
    terminal speed of the motion at constant ``a`` with the speed clipped to ``[0, v_max]``
    (a vehicle that reaches 0 stays stopped). The node is projected on each lane's *chain* (the
    lane followed by its successors: the route's next lane where the route continues, else the
    straightest successor; straight beyond the chain end), and the terminal is the chain point
    at ``s + ds`` shifted by each lateral offset of ``lateral_offsets`` (left positive), with
    velocity ``terminal speed x lane tangent``. Two primitives are added: *constant speed*
    (straight ahead along the node heading at the node speed) and *comfortable stop*
    (``-comfortable_deceleration`` along the node's lane, keeping its lateral offset, to a
    standstill). A node without any lane gets the primitives only (the stop goes straight ahead).

Selection (at most ``max_children`` per node)
    Candidates failing the exact limit checks at their first/last sample, and duplicates (the
    same terminal position, velocity and arrival time; the better-ranked one is kept), are
    dropped first. The rest is ranked: (1) the primitives (constant speed first), (2) the
    centerline terminals (offset 0), (3) the other offsets. Inside tiers 2 and 3 the order is
    *stratified over (lane, acceleration)*: the node's lanes take turns in a seeded random
    order, each lane walking a seeded random permutation of the accelerations from a different
    starting point (lane rank x max(1, Na // lanes)), so that a partial tier covers every lane
    and distinct accelerations; tier 3 goes in rounds, each round taking one not yet used
    offset of every stratum (the offsets of a stratum in a seeded random rotation) in that
    stratum order. Edges are then sampled and checked in ranking order (for the ego node all at
    once; for the stage-1 children a first window of ``max_children`` + a few per node, then
    the rest for the nodes still short) and the first ``max_children`` feasible ones are the
    node's children. The random numbers come from
    ``numpy.random.default_rng([seed, scene.seed mod 2^32])``: the same config and scene always
    give the same tree.

Feasibility (every sample of an edge, t = 0 included)
    signed speed >= ``min_speed``; ``|longitudinal acceleration| <= max_longitudinal_acceleration``;
    ``|lateral acceleration| <= max_lateral_acceleration``; ``|curvature| <= max_curvature``
    wherever the speed is at least ``curvature_min_speed``. Below that speed the flat-output
    curvature is ill-conditioned (it grows like 1/speed when a stop coincides with lateral
    motion), so a geometric bound takes over: on every step that touches a slow sample the
    heading change is at most ``max_curvature x distance travelled + heading_step_tolerance``
    (this also rejects sideways starts from standstill); the stored curvature is clipped to the
    limit at slow samples. An infeasible edge is dropped with its subtree; the constant-speed
    primitive (zero curvature and acceleration) is always feasible, so every node has at least
    one child.

Ego state
    Plans start exactly at the ego state at t0 (x, y, heading, speed = |velocity|) with the
    initial velocity along the heading. The cubic edge fixes position and velocity only, so the
    ego's current acceleration is neither estimated nor needed: the acceleration column at t0
    is each plan's own initial acceleration. The tree depends on the ego state, the map, the
    route (successor choice) and the scene seed (selection), never on the agents.

Result
    :func:`build_tree` returns :class:`TreePlans`, a :class:`~sparq.planning.plans.Plans`
    (``traj [max_plans, T+1, 6]``, ``mask``; padded rows hold the ego state) with per-plan,
    per-stage metadata: ``kind`` (:data:`KIND_LANE`, :data:`KIND_CONSTANT_SPEED`,
    :data:`KIND_COMFORT_STOP`), ``terminal_lane``, ``terminal_lane_slot`` (current / left /
    right), ``terminal_offset``, ``terminal_accel``, and ``stage1_index`` (the plan's stage-1
    child). Padded rows carry kind -1.

Every stage is computed at once for the candidate terminals of all its nodes (``[nodes,
candidates, steps]``); Python loops run only over stages and over the few distinct lanes of a
stage (to fetch their memoised successor chains). The per-element work (terminals, first/last
sample checks, ranking, edge sampling, chain look-ups) runs in compiled loops
(:mod:`sparq.planning._tree_kernels`) that compute the same values as the vectorised numpy
definitions, operation for operation.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from omegaconf import DictConfig

from sparq.config import NonNegative, Positive, PositiveInt, read_config, require, setting
from sparq.planning import _tree_kernels as _kernels
from sparq.planning._tree_kernels import (
    KIND_COMFORT_STOP, KIND_CONSTANT_SPEED, KIND_LANE, KIND_PADDING, SLOT_CURRENT, SLOT_LEFT, SLOT_NONE,
    SLOT_RIGHT, CandidateLayout, ChainArrays, EdgeLimits,
)
from sparq.planning.lanegraph import ChainBatch, LaneGraph, lane_graph
from sparq.planning.plans import PACCEL, PCURVATURE, PHEADING, PLAN_DIM, PSPEED, PX, PY, Plans
from sparq.scene.geometry import LaneIndex
from sparq.scene.model import HEADING, NO_LANE, VX, VY, X, Y, Scene

KIND_EMERGENCY_STOP = 3  # a whole plan, not a per-stage primitive of the kernels (see build_tree)
KIND_NAMES = {KIND_LANE: "lane", KIND_CONSTANT_SPEED: "constant_speed", KIND_COMFORT_STOP: "comfort_stop",
              KIND_EMERGENCY_STOP: "emergency_stop"}

_QUANTUM = 1e-3  # m, m/s, s: terminals closer than this are duplicates
_WINDOW_SLACK = 6  # candidates per node sampled beyond max_children in the first window
# LaneIndex.lookup's own weight of the heading error (m per rad): the tree uses the look-up as is
_HEADING_WEIGHT = float(inspect.signature(LaneIndex.lookup).parameters["heading_weight"].default)


@dataclass(frozen=True)
class TreeConfig:
    """Settings of the trajectory tree; defaults in ``conf/planner/tree.yaml``."""

    dt: Positive[float]
    stage_duration: Positive[float]
    num_stages: PositiveInt
    accelerations: tuple[float, ...]
    lateral_offsets: tuple[float, ...]
    max_children: int = setting(ge=2)  # room for the two primitives
    max_plans: PositiveInt
    v_max: Positive[float]
    comfortable_deceleration: Positive[float]
    min_speed: float = setting(le=0.0)
    max_longitudinal_acceleration: Positive[float]
    max_lateral_acceleration: Positive[float]
    max_curvature: Positive[float]
    curvature_min_speed: NonNegative[float]
    heading_step_tolerance: NonNegative[float]
    lane_max_heading_error: float = setting(gt=0.0, le=np.pi)
    lane_fallback_max_offset: NonNegative[float]
    chain_lookahead: NonNegative[float]
    chain_max_lanes: PositiveInt
    seed: int
    # m/s^2 of the emergency-stop plan (0: none, the datasets' tree); see build_tree
    emergency_deceleration: float = setting(0.0, ge=0.0)

    def __post_init__(self) -> None:
        k = self.stage_duration / self.dt
        require(abs(k - round(k)) < 1e-9, "stage_duration",
                f"must be a whole number of steps of dt={self.dt}, got {self.stage_duration}")
        for key in ("accelerations", "lateral_offsets"):
            values = getattr(self, key)
            require(len(values) >= 1, key, "needs at least one value")
            require(len(set(values)) == len(values), key, "values must be distinct")
        require(self.max_children ** self.num_stages <= self.max_plans, "max_plans",
                f"must be >= max_children ** num_stages = {self.max_children ** self.num_stages}")
        require(self.emergency_deceleration <= self.max_longitudinal_acceleration, "emergency_deceleration",
                f"must be <= max_longitudinal_acceleration = {self.max_longitudinal_acceleration} (the feasibility "
                f"limit), got {self.emergency_deceleration}")

    @classmethod
    def from_conf(cls, conf: DictConfig | dict) -> TreeConfig:
        """Build from the YAML (``load_conf("planner/tree")``); see :func:`read_config`."""
        return read_config(cls, conf, "planner.tree")

    @property
    def steps_per_stage(self) -> int:
        return int(round(self.stage_duration / self.dt))

    @property
    def horizon_steps(self) -> int:
        return self.steps_per_stage * int(self.num_stages)

    def edge_limits(self) -> EdgeLimits:
        """The stage duration and edge limits as the compiled kernels take them."""
        return EdgeLimits(float(self.stage_duration), float(self.min_speed), float(self.max_longitudinal_acceleration),
                          float(self.max_lateral_acceleration), float(self.max_curvature),
                          float(self.curvature_min_speed), float(self.curvature_min_speed) ** 2,
                          float(self.heading_step_tolerance))


@dataclass(frozen=True, eq=False)
class TreePlans(Plans):
    """The tree's plans (a :class:`Plans`) with per-plan, per-stage metadata ``[N, S]``."""

    kind: np.ndarray  # [N, S] int8: KIND_LANE / KIND_CONSTANT_SPEED / KIND_COMFORT_STOP, -1 padding
    terminal_lane: np.ndarray  # [N, S] int64: lane under the stage's terminal (-1: none/primitive)
    terminal_lane_slot: np.ndarray  # [N, S] int8: SLOT_CURRENT / SLOT_LEFT / SLOT_RIGHT, -1 none
    terminal_offset: np.ndarray  # [N, S] float: lateral offset from the lane centerline (nan: none)
    terminal_accel: np.ndarray  # [N, S] float: longitudinal target acceleration (nan: padding)
    stage1_index: np.ndarray  # [N] int64: index of the plan's stage-1 child (-1 padding)

    def __post_init__(self) -> None:
        super().__post_init__()
        n = self.traj.shape[0]
        for name in ("kind", "terminal_lane", "terminal_lane_slot", "terminal_offset", "terminal_accel"):
            a = getattr(self, name)
            if a.ndim != 2 or a.shape[0] != n:
                raise ValueError(f"tree_plans.{name}: expected shape [{n}, stages], got {a.shape}")
        if self.stage1_index.shape != (n,):
            raise ValueError(f"tree_plans.stage1_index: expected shape [{n}], got {self.stage1_index.shape}")

    def as_plans(self) -> Plans:
        """The bare :class:`Plans` (trajectories and mask only)."""
        return Plans(traj=self.traj, mask=self.mask)

    @property
    def constant_speed_plan(self) -> int:
        """Index of the plan that is the constant-speed primitive at every stage (-1: none)."""
        hit = np.flatnonzero(self.mask & np.all(self.kind == KIND_CONSTANT_SPEED, axis=1))
        return int(hit[0]) if len(hit) else -1

    @property
    def emergency_stop_plan(self) -> int:
        """Index of the emergency-stop plan (-1: none; ``emergency_deceleration`` 0)."""
        hit = np.flatnonzero(self.mask & np.all(self.kind == KIND_EMERGENCY_STOP, axis=1))
        return int(hit[0]) if len(hit) else -1

    @property
    def comfort_stop_plan(self) -> int:
        """Index of the plan that is the comfortable-stop primitive at every stage (-1: none)."""
        hit = np.flatnonzero(self.mask & np.all(self.kind == KIND_COMFORT_STOP, axis=1))
        return int(hit[0]) if len(hit) else -1

    def stopping(self, speed_tolerance: float = 1e-6) -> np.ndarray:
        """``[N]`` valid plans that end at a standstill."""
        return self.mask & (self.traj[:, -1, PSPEED] <= speed_tolerance)


# ----------------------------------------------------------------------------------------------
# Edges


@dataclass(frozen=True)
class Edges:
    """Sampled Hermite edges: ``samples [E, K+1, 6]`` (plan columns, sample 0 = the start) and
    ``feasible [E]``."""

    samples: np.ndarray
    feasible: np.ndarray


@lru_cache(maxsize=8)
def _power_matrices(steps: int, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matrices that turn cubic coefficients ``[p0, v0, c, d]`` into position, velocity and
    acceleration at ``t = 0, dt, ..., steps dt``."""
    t = np.arange(steps + 1) * dt
    one = np.ones_like(t)
    m_pos = np.stack([one, t, t * t, t * t * t])
    m_vel = np.stack([one, 2.0 * t, 3.0 * t * t])
    m_acc = np.stack([2.0 * one, 6.0 * t])
    for m in (m_pos, m_vel, m_acc):
        m.flags.writeable = False
    return m_pos, m_vel, m_acc


@lru_cache(maxsize=8)
def _sample_times(steps: int, dt: float) -> np.ndarray:
    """``[steps + 1]`` sample times ``0, dt, ..., steps dt`` of an edge."""
    t = np.arange(steps + 1) * dt
    t.flags.writeable = False
    return t


def hermite_edges(p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, v1: np.ndarray,
                  duration: np.ndarray, start_heading: np.ndarray, cfg: TreeConfig) -> Edges:
    """Cubic Hermite edges from ``(p0, v0)`` to ``(p1, v1)`` (all ``[E, 2]``) reached after
    ``duration [E]`` s (<= the stage duration; the edge stands still afterwards), sampled every
    ``dt`` over one stage, with their closed-form speed, heading, accelerations, curvature and
    feasibility (see the module docstring). ``start_heading [E]`` is the heading at the start
    (the direction of ``v0``; the heading held while the edge starts from standstill).

    Reversal detection and the standstill rules only run on the edges that ever drop below
    ``curvature_min_speed``: at higher speed a turn of the velocity by more than pi/2 between
    samples needs ``|acceleration| > sqrt(max_lon^2 + max_lat^2)`` at a sample, which the
    acceleration limits reject anyway."""
    p0, v0, p1, v1 = (np.ascontiguousarray(a) for a in np.broadcast_arrays(
        *(np.asarray(a, np.float64).reshape(-1, 2) for a in (p0, v0, p1, v1))))
    E, K = len(p0), cfg.steps_per_stage
    dur_raw, h0 = (np.ascontiguousarray(np.broadcast_to(np.asarray(a, np.float64).reshape(-1), (E,)))
                   for a in (duration, start_heading))
    dur = np.maximum(dur_raw, 1e-9)
    # Position, velocity and acceleration of both axes at the sample times as one product of
    # the coefficients [2E, 4] (rows: x of every edge, then y) with the powers of t.
    coef = _kernels.hermite_coefficients(p0, v0, p1, v1, dur)
    m_pos, m_vel, m_acc = _power_matrices(K, float(cfg.dt))
    samples, ux, uy, feasible, slow_rows, turn_y, turn_x, turn_limit = _kernels.edge_samples(
        coef @ m_pos, coef[:, 1:] @ m_vel, coef[:, 2:] @ m_acc, p0, p1, v1, dur_raw, dur,
        _sample_times(K, float(cfg.dt)), np.cos(h0), np.sin(h0), cfg.edge_limits())
    np.arctan2(uy, ux, out=samples[..., PHEADING])
    if len(slow_rows):
        feasible[slow_rows] &= np.all(np.arctan2(turn_y, turn_x) <= turn_limit, axis=1)
    return Edges(samples=samples, feasible=feasible)


def longitudinal_targets(speed: np.ndarray, accel: np.ndarray, duration: float,
                         v_max: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance ``ds``, terminal speed and time of arrival (the stage duration, or the time the
    motion stops) of the motion at constant ``accel`` from ``speed`` (broadcast), with the speed
    clipped to ``[0, v_max]``: a vehicle reaching 0 stays stopped, one reaching ``v_max`` holds it,
    and one above ``v_max`` changes its speed linearly to ``v_max``."""
    v = np.asarray(speed, np.float64)
    a = np.asarray(accel, np.float64)
    tau = float(duration)
    v_raw = v + a * tau
    v_end = np.minimum(np.maximum(v_raw, 0.0), v_max)
    ds = v * tau + (0.5 * tau * tau) * a
    stops = v_raw < 0.0
    t_stop = v / -np.minimum(a, -1e-12)
    ds = np.where(stops, 0.5 * v * t_stop, ds)
    arrival = np.where(stops, t_stop, tau)
    caps = v_raw > v_max
    if np.any(caps):
        t_cap = np.minimum(np.maximum((v_max - v) / np.maximum(a, 1e-12), 0.0), tau)
        capped = v * t_cap + 0.5 * a * t_cap * t_cap + v_max * (tau - t_cap)
        capped = np.where(v >= v_max, 0.5 * (v + v_max) * tau, capped)
        ds = np.where(caps, capped, ds)
    return ds, v_end, arrival


# ----------------------------------------------------------------------------------------------
# Tree


@dataclass
class _Children:
    """The kept children of one stage (flat over all nodes of the stage)."""

    parent: np.ndarray  # [M] index of the parent node
    samples: np.ndarray  # [M, K+1, 6]
    kind: np.ndarray
    lane: np.ndarray
    slot: np.ndarray
    offset: np.ndarray
    accel: np.ndarray
    node_lane: np.ndarray  # [M] lane the child node is known to lie on (-1: look it up)
    node_s: np.ndarray  # [M] its arc length on that lane
    node_d: np.ndarray  # [M] its lateral offset from that lane's centerline


def _node_lanes(graph: LaneGraph, pos: np.ndarray, heading: np.ndarray, cfg: TreeConfig,
                known: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None):
    """Lane, arc length and lateral offset under each node (-1 / nan where none): ``known``
    where given (lane >= 0), else the lane look-up (then its wider fallback).

    The look-up is ``LaneIndex.lookup`` (with the node headings), compiled: both passes share
    one nearest-vertex query."""
    if known is None:
        lane, s, d = np.full(len(pos), NO_LANE, np.int64), np.full(len(pos), np.nan), np.full(len(pos), np.nan)
    else:
        lane, s, d = (np.array(a) for a in known)
    ask = np.flatnonzero(lane == NO_LANE)
    if len(ask) == 0:
        return lane, s, d
    pts, hdg = pos[ask], heading[ask]
    vi = graph.nearest_vertices(pts)
    tables = graph.lookup_tables()  # LaneTables
    err = float(cfg.lane_max_heading_error)
    lane[ask], s[ask], d[ask] = _kernels.lane_lookup(pts, hdg, vi, tables, np.nan, err, _HEADING_WEIGHT)
    miss = np.flatnonzero(lane[ask] == NO_LANE)
    if len(miss) and cfg.lane_fallback_max_offset > 0:
        rows = ask[miss]
        lane[rows], s[rows], d[rows] = _kernels.lane_lookup(
            pts[miss], hdg[miss], vi[miss], tables, float(cfg.lane_fallback_max_offset), err, _HEADING_WEIGHT)
    return lane, s, d


def _end_samples_feasible(pos: np.ndarray, speed: np.ndarray, u_node: np.ndarray, p1: np.ndarray,
                          v1: np.ndarray, dur: np.ndarray, valid: np.ndarray, cfg: TreeConfig) -> np.ndarray:
    """``[n, C]`` whether the ``valid`` candidate edges pass the limits at their first sample
    (t = 0) and, for edges that run the whole stage, their last one: the same values
    :func:`hermite_edges` computes there, so a candidate failing this is infeasible."""
    kmax = float(cfg.max_curvature)
    ok, pending, cross_sq, v1_sq = _kernels.end_samples_feasible(pos, speed, u_node, p1, v1, dur, valid,
                                                                cfg.edge_limits())
    if len(pending):  # the curvature at the last sample, with numpy's power
        ok.ravel()[pending[~(cross_sq <= kmax * kmax * v1_sq ** 3)]] = False
    return ok


_HASH = np.array([1, 1000003, 998244353, 2654435761, 7919 * 104729], np.int64)


@lru_cache(maxsize=16)
def _candidate_layout(accels: tuple[float, ...], offsets: tuple[float, ...]) -> CandidateLayout:
    """Lane slot, acceleration index and offset index of each lane terminal, in the order
    ``[3 lanes, Na, No]`` flattened (the primitives come before them)."""
    na, no = len(accels), len(offsets)
    slot = np.repeat(np.arange(3), na * no)
    accel = np.tile(np.repeat(np.arange(na), no), 3)
    offset = np.tile(np.arange(no), 3 * na)
    return CandidateLayout(slot, accel, offset, np.asarray(offsets), np.asarray(accels))


def _expand(graph: LaneGraph, route: tuple[int, ...], pos: np.ndarray, heading: np.ndarray,
            speed: np.ndarray, rng: np.random.Generator, cfg: TreeConfig,
            known: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> _Children:
    """Candidate terminals of every node, their ranking, and the first ``max_children``
    feasible edges of each node in that ranking. ``known``: lane, arc length and offset of
    nodes built on a lane (from the previous stage), -1 where the lane must be looked up."""
    n = len(pos)
    mp = graph.map
    tau = float(cfg.stage_duration)
    layout = _candidate_layout(tuple(cfg.accelerations), tuple(cfg.lateral_offsets))
    acc = layout.accels
    na = len(acc)
    C = 2 + len(layout.slot_of)  # the 2 primitives, then the lane terminals
    u_node = np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # [n, 2]
    lane, s_lane, d_lane = _node_lanes(graph, pos, heading, cfg, known)
    has = lane != NO_LANE
    lanes = np.full((n, 3), NO_LANE, np.int64)
    lanes[has, SLOT_CURRENT] = lane[has]
    lanes[has, SLOT_LEFT] = mp.lane_left[lane[has]]
    lanes[has, SLOT_RIGHT] = mp.lane_right[lane[has]]
    lane_ok = lanes != NO_LANE  # [n, 3]

    # Longitudinal motion [n, Na + 1]: the accelerations, then the comfortable stop.
    ds, v_end, arrival = _kernels.longitudinal(speed, np.append(acc, -cfg.comfortable_deceleration), tau,
                                               float(cfg.v_max))
    # Chain arc length st [n, 3, Na + 1] of every (lane, acceleration) target, its point and
    # tangent (the last column, the comfortable stop, is used on the current lane).
    uniq, chain = _kernels.lane_chains(lanes)  # chain [n, 3]: index of the lane's chain in the batch
    st = np.zeros((n, 3, na + 1))
    centre = tangent = np.zeros((n, 3, na + 1, 2))
    chains = _no_chains()
    if len(uniq):
        chains = ChainBatch([graph.chain(int(ln), cfg.chain_lookahead, int(cfg.chain_max_lanes), route)
                             for ln in uniq]).arrays()
        s0 = np.repeat(np.where(has, s_lane, 0.0)[:, None], 3, axis=1)
        nb = lane_ok.copy()
        nb[:, SLOT_CURRENT] = False
        if nb.any():
            rows = np.nonzero(nb)[0]
            s0[nb] = _kernels.chain_project(chains, chain[nb], pos[rows])[0]
        st = s0[:, :, None] + ds[:, None, :]
        centre, tangent = _kernels.chain_interpolate_tangent(chains, np.repeat(chain.ravel(), na + 1), st.ravel())
        centre, tangent = centre.reshape(n, 3, na + 1, 2), tangent.reshape(n, 3, na + 1, 2)
    p1, v1, dur, valid = _kernels.candidate_terminals(pos, speed, u_node, ds, v_end, arrival, has, lane_ok,
                                                      d_lane, centre, tangent, layout, tau)
    # Exact checks of the first and last samples (cheap, [n, C]) rule out most infeasible
    # candidates before any edge is sampled.
    ok = _end_samples_feasible(pos, speed, u_node, p1, v1, dur, valid, cfg)
    # Ranking, duplicates (same node, terminal and arrival: the best key is kept) dropped.
    u = rng.random((n, na + 3 + 3 * na))
    rank, kept = _kernels.rank_candidates(u, lane_ok, ok, p1, v1, dur, layout, 1.0 / _QUANTUM, _HASH)

    # Feasibility is evaluated lazily, in ranking order: a first window of a little more than
    # max_children candidates per node, then everything left for the nodes still short.
    kids = min(int(cfg.max_children), C)
    first_window = C if n == 1 else kids + _WINDOW_SLACK  # one node (the ego): all at once
    feasible = np.zeros((n, C), bool)  # by rank position
    row_of = np.full((n, C), -1, np.int64)  # row of the evaluated edge in `parts`
    parts: list[np.ndarray] = []
    nodes, lo, hi, done = np.arange(n), 0, first_window, 0
    for _ in range(2):
        wn, wr, wc = _kernels.window(rank, kept, lo, hi, nodes)
        if len(wn) == 0:
            break
        e = hermite_edges(pos[wn], speed[wn, None] * u_node[wn], p1[wn, wc], v1[wn, wc], dur[wn, wc],
                          heading[wn], cfg)
        feasible[wn, wr] = e.feasible
        row_of[wn, wr] = done + np.arange(len(wn))
        done += len(wn)
        parts.append(e.samples)
        nodes, lo, hi = np.flatnonzero(feasible.sum(axis=1) < kids), first_window, C
    pn, pc, rows = _kernels.choose(feasible, row_of, rank, kids)
    samples = (parts[0] if len(parts) == 1 else np.concatenate(parts, axis=0))[rows]

    # Metadata of the kept children only.
    kind, slot, offset, accel, t_lane, node_lane, node_s, node_d = _kernels.children_metadata(
        pn, pc, has, d_lane, layout, float(cfg.comfortable_deceleration), chain, st, mp.lane_width, chains)
    return _Children(parent=pn, samples=samples, kind=kind, lane=t_lane, slot=slot, offset=offset,
                     accel=accel, node_lane=node_lane, node_s=node_s, node_d=node_d)


@lru_cache(maxsize=1)
def _no_chains() -> ChainArrays:
    """Stand-ins for the chain arrays of :func:`_kernels.children_metadata` when no node has a
    lane (no child then needs them)."""
    xy, vec, ints = np.zeros((1, 2)), np.zeros(1), np.zeros(1, np.int64)
    return ChainArrays(xy, xy, xy, vec, ints, ints, vec, vec, vec, ints, ints, ints)


def build_tree(scene: Scene, cfg: TreeConfig, lane_index: LaneIndex | LaneGraph | None = None) -> TreePlans:
    """The ego's candidate plans: a tree of ``num_stages`` stages with at most ``max_children``
    children per node, padded to ``max_plans`` (see the module docstring for every rule).
    ``lane_index`` (a ``LaneIndex`` or ``LaneGraph`` of ``scene.map``) is reused when given."""
    if abs(float(scene.dt) - float(cfg.dt)) > 1e-9:
        raise ValueError(f"scene.dt = {scene.dt} s but planner.tree.dt = {cfg.dt} s")
    graph = lane_graph(scene.map, lane_index)
    ego = scene.ego[-1]
    x0, y0, h0 = float(ego[X]), float(ego[Y]), float(ego[HEADING])
    v0 = float(np.hypot(ego[VX], ego[VY]))
    route = tuple(int(r) for r in scene.route)
    rng = np.random.default_rng([int(cfg.seed) & 0xFFFFFFFF, int(scene.seed) & 0xFFFFFFFF])
    pos, heading, speed = np.array([[x0, y0]]), np.array([h0]), np.array([v0])
    stages: list[_Children] = []
    known = None
    for _ in range(int(cfg.num_stages)):
        ch = _expand(graph, route, pos, heading, speed, rng, cfg, known)
        stages.append(ch)
        end = ch.samples[:, -1]
        pos, heading, speed = end[:, [PX, PY]], end[:, PHEADING], np.maximum(end[:, PSPEED], 0.0)
        known = (ch.node_lane, ch.node_s, ch.node_d)
    # Walk back from the leaves to collect each plan's edges.
    S = len(stages)
    n_leaves = len(stages[-1].parent)
    idx = [np.arange(n_leaves)]
    for s in range(S - 1, 0, -1):
        idx.insert(0, stages[s].parent[idx[0]])
    N, T = int(cfg.max_plans), cfg.horizon_steps
    start = np.array([x0, y0, h0, v0, 0.0, 0.0])
    traj = np.empty((N, T + 1, PLAN_DIM))
    traj[n_leaves:] = start  # padding: the ego state at every step
    traj[:n_leaves, 0] = start
    first = stages[0].samples[idx[0], 0]
    traj[:n_leaves, 0, PACCEL], traj[:n_leaves, 0, PCURVATURE] = first[:, PACCEL], first[:, PCURVATURE]
    mask = np.zeros(N, bool)
    mask[:n_leaves] = True
    K = cfg.steps_per_stage
    kind = np.full((N, S), KIND_PADDING, np.int8)
    lane = np.full((N, S), NO_LANE, np.int64)
    slot = np.full((N, S), SLOT_NONE, np.int8)
    offset = np.full((N, S), np.nan)
    accel = np.full((N, S), np.nan)
    for s, (ch, ix) in enumerate(zip(stages, idx)):
        _kernels.gather_stage(traj, ch.samples, ix, 1 + s * K)
        kind[:n_leaves, s], lane[:n_leaves, s], slot[:n_leaves, s] = ch.kind[ix], ch.lane[ix], ch.slot[ix]
        offset[:n_leaves, s], accel[:n_leaves, s] = ch.offset[ix], ch.accel[ix]
    stage1 = np.full(N, -1, np.int64)
    stage1[:n_leaves] = idx[0]
    if cfg.emergency_deceleration > 0:
        comfort = np.flatnonzero(mask & np.all(kind == KIND_COMFORT_STOP, axis=1))
        row = n_leaves if n_leaves < N else N - 1  # a full tree gives up its last (lowest-ranked) plan
        path = traj[comfort[0]] if len(comfort) else None
        traj[row] = emergency_stop(start, path, float(cfg.emergency_deceleration), cfg.dt, T)
        mask[row] = True
        kind[row], lane[row], slot[row], offset[row] = KIND_EMERGENCY_STOP, NO_LANE, SLOT_NONE, np.nan
        accel[row], stage1[row] = -float(cfg.emergency_deceleration), -1
    return TreePlans(traj=traj, mask=mask, kind=kind, terminal_lane=lane, terminal_lane_slot=slot,
                     terminal_offset=offset, terminal_accel=accel, stage1_index=stage1)


def emergency_stop(start: np.ndarray, path: np.ndarray | None, deceleration: float, dt: float,
                   steps: int) -> np.ndarray:
    """``[steps + 1, 6]`` the hardest stop the vehicle can make: ``-deceleration`` (the braking
    limit) from the start state ``[6]`` to a standstill, along ``path`` (the comfortable-stop
    plan, which follows the node's lane and covers more ground than this stop) or straight ahead
    without one. The path is re-timed by arc length: same geometry, a shorter stopping distance."""
    v0 = max(float(start[PSPEED]), 0.0)
    t = np.arange(steps + 1) * dt
    t_stop = v0 / deceleration
    tt = np.minimum(t, t_stop)
    s = v0 * tt - 0.5 * deceleration * tt * tt
    out = np.empty((steps + 1, PLAN_DIM))
    out[:, PSPEED] = np.maximum(v0 - deceleration * tt, 0.0)
    out[:, PACCEL] = np.where(t < t_stop, -deceleration, 0.0)
    if path is None:
        out[:, PX] = start[PX] + s * np.cos(start[PHEADING])
        out[:, PY] = start[PY] + s * np.sin(start[PHEADING])
        out[:, PHEADING], out[:, PCURVATURE] = start[PHEADING], 0.0
        return out
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(path[:, PX]), np.diff(path[:, PY])))])
    keep = np.concatenate([[True], np.diff(cum) > 1e-9])  # np.interp needs increasing abscissae
    cum, p = cum[keep], path[keep]
    out[:, PX] = np.interp(s, cum, p[:, PX])
    out[:, PY] = np.interp(s, cum, p[:, PY])
    out[:, PHEADING] = np.interp(s, cum, np.unwrap(p[:, PHEADING]))
    out[:, PCURVATURE] = np.interp(s, cum, p[:, PCURVATURE])
    out[:, PHEADING] = (out[:, PHEADING] + np.pi) % (2 * np.pi) - np.pi
    out[0] = [start[PX], start[PY], start[PHEADING], v0, out[0, PACCEL], out[0, PCURVATURE]]
    return out


__all__ = [
    "TreeConfig", "TreePlans", "Edges", "build_tree", "hermite_edges", "longitudinal_targets",
    "KIND_PADDING", "KIND_LANE", "KIND_CONSTANT_SPEED", "KIND_COMFORT_STOP", "KIND_EMERGENCY_STOP", "KIND_NAMES",
    "emergency_stop",
    "SLOT_NONE", "SLOT_CURRENT", "SLOT_LEFT", "SLOT_RIGHT",
]
