"""Model inputs: (perceived scene, monitor report, plans) -> padded arrays with masks (SPEC 9).

:func:`build_features` is the one function that turns a scene into network inputs; training
(the DataModule) and the runtime monitor both call it, so the two can never disagree. Every
array is in the ego frame at t0 (ego at the origin, heading along +x): a scene that is not is
transformed first, together with the report and the plans. Output (float32 features, bool
masks; sizes from ``conf/model/features/default.yaml``):

==================  ===================  ======================================================
key                 shape                features
==================  ===================  ======================================================
``ego``             ``[H, 9]``           x, y, cos h, sin h, vx, vy, speed, length, width
``ego_mask``        ``[H]``              step exists in the scene's history
``agents``          ``[A, H, 13]``       ego features + type one-hot (vehicle, ped, cyclist, static)
``agents_mask``     ``[A, H]``           agent observed at that step (padding agents all False)
``road``            ``[R, P, 17]``       x, y, direction cos/sin, kind one-hot (lane, road edge,
                                         lane boundary, crosswalk, stop line, area), connector,
                                         on-route, speed limit, light one-hot at t0
                                         (unknown, green, yellow, red)
``road_mask``       ``[R, P]``           point exists (padding polylines all False)
``monitor``         ``[14]``             x, y, cos h, sin h, speed, length, width, type one-hot,
                                         velocity_valid, size_valid, valid; all zero when the
                                         monitor reports nothing, a field group zero when the
                                         report leaves it out (a position-only report)
``plans``           ``[N, T_p, 16]``     x, y, cos h, sin h, speed, acceleration, curvature at
                                         every ``plan_stride``-th step after t0; relative to the
                                         route centerline: progress s - s_ego, lateral offset d,
                                         cos/sin heading error, route speed limit, speed over it;
                                         drivable-area margin (``drivable_margin``); gap to the
                                         nearest perceived agent and to the reported agent, both
                                         moved at constant velocity (``agent_gaps``)
``plans_mask``      ``[N]``              plan exists
==================  ===================  ======================================================

With ``base_score: rules`` every plan step also carries the planner's own safety score of that
plan on the perceived scene (the same for all its steps, ``BASE_FEATURES``, 18 columns appended
to ``plans``): the robustness of the seven rules (divided by ``base_robustness_scale``), whether
each is satisfied, the reward (``(R - base_reward_offset) / base_reward_scale``) and the class
one-hot. The caller passes them as ``planner_labels`` (what :class:`sparq.planning.Labeller`
returns for the perceived scene and the plans: the planner has them before the monitor runs).

Agents are the ``max_agents`` nearest to the ego (by their last observed position) within
``agent_radius``; road polylines are chunks of at most ``points_per_polyline`` points (long
segments densified to ``point_spacing``), the ``max_polylines`` nearest within ``map_radius``.
Positions are divided by ``position_scale`` and so on (the ``*_scale`` keys).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from numba import njit

from sparq.config import Positive, PositiveInt, read_config, require, setting
from sparq.failures import (
    F_HEADING, F_LENGTH, F_SPEED, F_TYPE, F_VALID, F_WIDTH, F_X, F_Y, R_SIZE_VALID, R_VELOCITY_VALID, REPORT_DIM,
    REPORT_FEATURES, as_report,
)
from sparq.scene.geometry import DrivableArea, PolylineIndex, drivable_rings, route_polyline
from sparq.planning.plans import PACCEL, PCURVATURE, PHEADING, PSPEED, PX, PY, Plans
from sparq.planning.reward import CLASS_NAMES, NUM_CLASSES
from sparq.planning.rules import NUM_RULES, RULE_NAMES
from sparq.scene.model import (
    AGENT_TYPES, HEADING, LANE_BOUNDARY, LENGTH, LIGHT_STATES, ROAD_EDGE, VX, VY, WIDTH, X, Y,
    MapData, Scene, last_valid_step,
)

EGO_FEATURES = ("x", "y", "cos_heading", "sin_heading", "vx", "vy", "speed", "length", "width")
AGENT_FEATURES = EGO_FEATURES + tuple(f"type_{t}" for t in AGENT_TYPES)
ROAD_KINDS = ("lane", "road_edge", "lane_boundary", "crosswalk", "stop_line", "area")
ROAD_FEATURES = (("x", "y", "dir_cos", "dir_sin") + tuple(f"kind_{k}" for k in ROAD_KINDS)
                 + ("connector", "on_route", "speed_limit") + tuple(f"light_{s}" for s in LIGHT_STATES))
MONITOR_FEATURES = (("x", "y", "cos_heading", "sin_heading", "speed", "length", "width")
                    + tuple(f"type_{t}" for t in AGENT_TYPES) + ("velocity_valid", "size_valid", "valid"))
PLAN_FEATURES = ("x", "y", "cos_heading", "sin_heading", "speed", "acceleration", "curvature",
                 "route_progress", "route_offset", "route_cos_error", "route_sin_error", "route_speed_limit",
                 "route_over_limit", "drivable_margin", "gap_agents", "gap_monitor")
#: the planner's own safety score of a plan (``base_score: rules``), appended to every plan step
BASE_FEATURES = (tuple(f"robustness_{r}" for r in RULE_NAMES) + tuple(f"satisfied_{r}" for r in RULE_NAMES)
                 + ("reward",) + tuple(f"class_{c}" for c in CLASS_NAMES))
BASE_DIM = len(BASE_FEATURES)
#: column slices of BASE_FEATURES
BASE_ROBUSTNESS = slice(0, NUM_RULES)
BASE_SATISFIED = slice(NUM_RULES, 2 * NUM_RULES)
BASE_REWARD = 2 * NUM_RULES
BASE_CLASS = slice(2 * NUM_RULES + 1, 2 * NUM_RULES + 1 + NUM_CLASSES)

_LANE, _EDGE, _BOUNDARY, _CROSSWALK, _STOP_LINE, _AREA = range(len(ROAD_KINDS))


@dataclass(frozen=True)
class FeatureConfig:
    """Sizes and scales of the model inputs (defaults: ``conf/model/features/default.yaml``)."""

    history: PositiveInt
    max_agents: PositiveInt
    agent_radius: Positive[float]
    max_polylines: PositiveInt
    points_per_polyline: int = setting(ge=2)
    point_spacing: Positive[float]
    map_radius: Positive[float]
    plan_horizon: PositiveInt
    plan_stride: PositiveInt
    position_scale: Positive[float]
    speed_scale: Positive[float]
    size_scale: Positive[float]
    accel_scale: Positive[float]
    curvature_scale: Positive[float]
    lateral_scale: Positive[float]
    drivable_margin: bool
    margin_resolution: Positive[float]
    margin_clip: Positive[float]
    agent_gaps: bool
    gap_clip: Positive[float]
    # the planner's safety score as an input (none: the paper's network; rules: BASE_FEATURES);
    # the defaults are those of checkpoints made before the option existed
    base_score: Literal["none", "rules"] = "none"
    base_robustness_scale: Positive[float] = 10.0
    base_reward_offset: float = 128.0
    base_reward_scale: Positive[float] = 128.0

    @classmethod
    def from_conf(cls, cfg: Mapping[str, Any]) -> FeatureConfig:
        """Build from the YAML (``model.features``); see :func:`read_config`."""
        return read_config(cls, cfg, "model.features")

    def __post_init__(self) -> None:
        require(self.plan_horizon % self.plan_stride == 0, "model.features.plan_stride",
                f"must divide plan_horizon={self.plan_horizon}, got {self.plan_stride}")

    @property
    def plan_steps(self) -> int:
        """T_p: plan tokens per plan."""
        return self.plan_horizon // self.plan_stride

    @property
    def dims(self) -> dict[str, int]:
        """Feature width of every input kind (the network's input sizes)."""
        return {"ego": len(EGO_FEATURES), "agents": len(AGENT_FEATURES), "road": len(ROAD_FEATURES),
                "monitor": len(MONITOR_FEATURES), "plans": len(PLAN_FEATURES) + self.base_dim}

    @property
    def base_dim(self) -> int:
        """Columns of the planner's score at the end of every plan step (0 without it)."""
        return BASE_DIM if self.base_score == "rules" else 0


# ---- frames -------------------------------------------------------------------------------
def _ego_pose(scene: Scene) -> tuple[float, float, float]:
    e = scene.ego[-1]
    return float(e[X]), float(e[Y]), float(e[HEADING])


def _is_identity(pose: tuple[float, float, float]) -> bool:
    return abs(pose[0]) < 1e-6 and abs(pose[1]) < 1e-6 and abs(pose[2]) < 1e-9


def _to_frame(xy: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Points ``[..., 2]`` in the frame of ``pose`` (x, y, heading)."""
    if _is_identity(pose):
        return xy
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dy = xy[..., 0] - pose[0], xy[..., 1] - pose[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def _rotate(v: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Vectors ``[..., 2]`` (velocities) rotated into the frame of ``pose``."""
    if _is_identity(pose):
        return v
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], axis=-1)


# ---- agents and ego -----------------------------------------------------------------------
def _state_features(states: np.ndarray, pose: tuple[float, float, float], cfg: FeatureConfig) -> np.ndarray:
    """``[..., 7]`` agent states -> ``[..., 9]`` ego-frame features (EGO_FEATURES)."""
    xy = _to_frame(states[..., :2], pose) / cfg.position_scale
    h = states[..., HEADING] - pose[2]
    v = _rotate(states[..., VX:VY + 1], pose) / cfg.speed_scale
    speed = np.hypot(v[..., 0], v[..., 1])
    size = states[..., LENGTH:WIDTH + 1] / cfg.size_scale
    return np.concatenate([xy, np.cos(h)[..., None], np.sin(h)[..., None], v, speed[..., None], size], axis=-1)


def _fit_history(a: np.ndarray, H: int, axis: int) -> tuple[np.ndarray, int]:
    """Keep the last ``H`` steps along ``axis``; returns (array, number of front pad steps)."""
    n = a.shape[axis]
    if n >= H:
        return a[(slice(None),) * axis + (slice(n - H, n),)], 0
    return a, H - n


def _ego_features(scene: Scene, pose, cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    H = cfg.history
    ego, pad = _fit_history(scene.ego, H, axis=0)
    out = np.zeros((H, len(EGO_FEATURES)), np.float32)
    mask = np.zeros(H, bool)
    out[pad:] = _state_features(ego, pose, cfg)
    mask[pad:] = True
    return out, mask


def _agent_features(scene: Scene, pose, cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    H, A = cfg.history, cfg.max_agents
    out = np.zeros((A, H, len(AGENT_FEATURES)), np.float32)
    mask = np.zeros((A, H), bool)
    if scene.num_agents == 0:
        return out, mask
    states, pad = _fit_history(scene.agents, H, axis=1)
    valid, _ = _fit_history(scene.agents_valid, H, axis=1)
    seen = valid.any(axis=1)
    last = last_valid_step(valid)  # last observed step
    last_xy = _to_frame(states[np.arange(len(states)), last, :2], pose)
    dist = np.where(seen, np.hypot(last_xy[:, 0], last_xy[:, 1]), np.inf)
    order = np.argsort(dist, kind="stable")
    keep = order[dist[order] <= cfg.agent_radius][:A]
    n = len(keep)
    feats = _state_features(states[keep], pose, cfg)  # [n, H', 9]
    onehot = np.eye(len(AGENT_TYPES), dtype=np.float32)[scene.agents_type[keep]]  # [n, 4]
    v = valid[keep]
    out[:n, pad:, :len(EGO_FEATURES)] = feats
    out[:n, pad:, len(EGO_FEATURES):] = onehot[:, None, :]
    out[:n, pad:] *= v[..., None]  # unobserved steps carry zeros
    mask[:n, pad:] = v
    return out, mask


# ---- road graph ---------------------------------------------------------------------------
def _close_rings(xy: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Polygons (CSR, not closed) -> closed polylines (first vertex repeated at the end)."""
    counts = np.diff(offsets)
    keep = counts > 0
    starts, counts = offsets[:-1][keep], counts[keep]
    new_counts = counts + 1
    new_off = np.zeros(len(new_counts) + 1, np.int64)
    new_off[1:] = np.cumsum(new_counts)
    local = np.arange(new_off[-1]) - np.repeat(new_off[:-1], new_counts)
    idx = np.repeat(starts, new_counts) + local
    idx = np.where(local == np.repeat(counts, new_counts), np.repeat(starts, new_counts), idx)
    return xy[idx], new_off


def _densify(xy: np.ndarray, poly: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Insert points so that consecutive points of a polyline are at most ``spacing`` apart.

    ``xy [Q, 2]`` points, ``poly [Q]`` polyline id of each point (sorted). Returns the same pair.
    """
    if len(xy) < 2:
        return xy, poly
    same = poly[1:] == poly[:-1]
    seg_len = np.hypot(*(xy[1:] - xy[:-1]).T)
    # (the tolerance keeps the count stable when a length is a whole number of spacings)
    n_sub = np.where(same, np.maximum(np.ceil(seg_len / spacing - 1e-6), 1), 1).astype(np.int64)
    # Every point except the last of each polyline emits n_sub points along its outgoing segment.
    is_last = np.append(~same, True)
    emit = np.ones(len(xy), np.int64)
    emit[:-1] = np.where(same, n_sub, 1)
    src = np.repeat(np.arange(len(xy)), emit)
    frac = (np.arange(len(src)) - np.repeat(np.cumsum(emit) - emit, emit)) / np.repeat(
        np.where(is_last, 1, np.append(n_sub, 1)), emit)
    nxt = np.minimum(src + 1, len(xy) - 1)
    step = np.where(is_last[src, None], 0.0, xy[nxt] - xy[src])
    return xy[src] + frac[:, None] * step, poly[src]


@dataclass(frozen=True)
class RoadGeometry:
    """The pose-free part of the road features of one map, in the map's own frame: every
    polyline densified and cut into chunks (computed once per map, see :class:`FeatureCache`)."""

    xy: np.ndarray  # [Q, 2] densified points
    direction: np.ndarray  # [Q, 2] unit direction of each point (towards the next point)
    pidx: np.ndarray  # [C, P] point index of every chunk point (padding repeats the first)
    pmask: np.ndarray  # [C, P] chunk point exists
    kind: np.ndarray  # [C] road kind (ROAD_KINDS index)
    lane: np.ndarray  # [C] lane of a lane chunk / of the lane a stop line controls, else -1
    centre: np.ndarray  # [C, 2] centre of the bounding box of a chunk's points
    radius: np.ndarray  # [C] largest distance of a chunk point from its centre


def road_geometry(m: MapData, cfg: FeatureConfig) -> RoadGeometry | None:
    """Steps 1-3 of the road features (None for a map without polylines): every polyline of the
    map as points with per-polyline attributes, densified to ``point_spacing``, point
    directions, chunks of at most ``points_per_polyline`` points sharing their end points."""
    P = cfg.points_per_polyline
    # 1. every polyline of the map as (points, polyline id) with per-polyline attributes.
    stop_off = np.arange(len(m.stop_line_xy) + 1, dtype=np.int64) * 2
    cw_xy, cw_off = _close_rings(m.crosswalk_xy, m.crosswalk_offsets)
    ar_xy, ar_off = _close_rings(m.area_xy, m.area_offsets)
    parts = [
        (m.lane_xy, m.lane_offsets, np.full(m.num_lanes, _LANE)),
        (m.line_xy, m.line_offsets, np.where(m.line_type == ROAD_EDGE, _EDGE,
                                             np.where(m.line_type == LANE_BOUNDARY, _BOUNDARY, _EDGE))),
        (cw_xy, cw_off, np.full(len(cw_off) - 1, _CROSSWALK)),
        (m.stop_line_xy.reshape(-1, 2), stop_off, np.full(len(m.stop_line_xy), _STOP_LINE)),
        (ar_xy, ar_off, np.full(len(ar_off) - 1, _AREA)),
    ]
    # Lane attributes for lanes; stop lines inherit the light of the lane they control.
    lane_of_poly = [np.arange(m.num_lanes), np.full(len(m.line_offsets) - 1, -1),
                    np.full(len(cw_off) - 1, -1), m.stop_line_lane, np.full(len(ar_off) - 1, -1)]
    xy = np.concatenate([p[0] for p in parts]).reshape(-1, 2).astype(np.float64)
    counts = np.concatenate([np.diff(p[1]) for p in parts]).astype(np.int64)
    kind = np.concatenate([p[2] for p in parts]).astype(np.int64)
    lane = np.concatenate(lane_of_poly).astype(np.int64)
    poly = np.repeat(np.arange(len(counts)), counts)
    if len(xy) == 0:
        return None
    xy, poly = _densify(xy, poly, cfg.point_spacing)
    # 2. direction of every point: towards the next point of its polyline (last: from previous).
    d = np.zeros_like(xy)
    same = poly[1:] == poly[:-1]
    fwd = xy[1:] - xy[:-1]
    d[:-1][same] = fwd[same]
    last = np.append(~same, True)
    has_prev = np.insert(same, 0, False)
    d[last & has_prev] = fwd[(last & has_prev)[1:]]
    norm = np.hypot(d[:, 0], d[:, 1])
    d = np.where(norm[:, None] > 0, d / np.maximum(norm, 1e-12)[:, None], 0.0)
    # 3. chunks of at most P points, consecutive chunks sharing one end point.
    n_pts = np.bincount(poly, minlength=len(counts))
    start = np.zeros(len(counts) + 1, np.int64)
    start[1:] = np.cumsum(n_pts)
    n_chunks = np.where(n_pts > 0, np.maximum(np.ceil((n_pts - 1) / (P - 1)), 1), 0).astype(np.int64)
    chunk_poly = np.repeat(np.arange(len(counts)), n_chunks)
    chunk_no = np.arange(len(chunk_poly)) - np.repeat(np.cumsum(n_chunks) - n_chunks, n_chunks)
    first = start[chunk_poly] + chunk_no * (P - 1)
    length = np.minimum(P, n_pts[chunk_poly] - chunk_no * (P - 1))
    local = np.arange(P)
    pmask = local[None, :] < length[:, None]
    pidx = np.where(pmask, first[:, None] + local[None, :], first[:, None])
    pts = xy[pidx]  # [C, P, 2] (padding repeats the first point: inside the box)
    centre = 0.5 * (pts.min(axis=1) + pts.max(axis=1))
    radius = np.hypot(*(pts - centre[:, None, :]).transpose(2, 0, 1)).max(axis=1)
    geometry = RoadGeometry(xy, d, pidx, pmask, kind[chunk_poly], lane[chunk_poly], centre, radius)
    _frozen(tuple(vars(geometry).values()))
    return geometry


def _road_features(scene: Scene, pose, cfg: FeatureConfig,
                   geometry: RoadGeometry | None) -> tuple[np.ndarray, np.ndarray]:
    """Step 4 of the road features: the map's chunks (``geometry`` of ``scene.map``) moved into
    the ego frame, the ``max_polylines`` nearest within ``map_radius`` with their attributes."""
    m = scene.map
    R, P = cfg.max_polylines, cfg.points_per_polyline
    if geometry is None:
        return np.zeros((R, P, len(ROAD_FEATURES)), np.float32), np.zeros((R, P), bool)
    # 4. the nearest chunks within map_radius (chunks whose bounding circle lies beyond it skipped:
    # the same selection as measuring them all).
    c = _to_frame(geometry.centre, pose)
    near = np.flatnonzero(np.hypot(c[:, 0], c[:, 1]) - geometry.radius <= cfg.map_radius + 1e-6)
    pidx, pmask = geometry.pidx[near], geometry.pmask[near]
    if _is_identity(pose):
        xy, d = geometry.xy, geometry.direction
    else:  # move only the points of those chunks
        used = np.unique(pidx)
        xy, d = _to_frame(geometry.xy[used], pose), _rotate(geometry.direction[used], pose)
        pidx = np.searchsorted(used, pidx)
    dist = np.where(pmask, np.hypot(xy[pidx, 0], xy[pidx, 1]), np.inf).min(axis=1)
    order = np.argsort(dist, kind="stable")
    sel = order[dist[order] <= cfg.map_radius][:R]
    n = len(sel)
    pidx, pmask, kind, ln = pidx[sel], pmask[sel], geometry.kind[near[sel]], geometry.lane[near[sel]]
    out = np.zeros((R, P, len(ROAD_FEATURES)), np.float32)
    mask = np.zeros((R, P), bool)
    attrs = np.zeros((n, len(ROAD_FEATURES) - 4), np.float32)
    attrs[np.arange(n), kind] = 1.0
    is_lane = ln >= 0
    k0 = len(ROAD_KINDS)
    lane_safe = np.where(is_lane, ln, 0)
    if m.num_lanes:
        on_route = np.zeros(m.num_lanes, bool)
        on_route[scene.route] = True
        light_t0 = scene.light_state_of_lane()[:, 0]
        attrs[:, k0] = np.where(kind == _LANE, m.lane_is_connector[lane_safe], False)
        attrs[:, k0 + 1] = np.where(kind == _LANE, on_route[lane_safe], False)
        attrs[:, k0 + 2] = np.where(kind == _LANE, m.lane_speed_limit[lane_safe] / cfg.speed_scale, 0.0)
        light = np.where(is_lane, light_t0[lane_safe], 0)
        attrs[np.arange(n), k0 + 3 + light] = 1.0
    else:
        attrs[:, k0 + 3] = 1.0  # light unknown
    out[:n, :, 0:2] = xy[pidx] / cfg.position_scale
    out[:n, :, 2:4] = d[pidx]
    out[:n, :, 4:] = attrs[:, None, :]
    out[:n] *= pmask[..., None]
    mask[:n] = pmask
    return out, mask


# ---- monitor and plans --------------------------------------------------------------------
def _check_report(report: np.ndarray | Sequence[float] | None) -> np.ndarray | None:
    """The report as ``[REPORT_DIM]`` floats (a bare ``[8]`` failure vector is a full report),
    None for "no report"; refuses what a report cannot be, naming the field."""
    if report is None:
        return None
    f = as_report(report)
    if not np.isfinite(f).all():
        raise ValueError(f"report: non-finite values {f.tolist()} (fields {', '.join(REPORT_FEATURES)})")
    for i in (F_VALID, R_VELOCITY_VALID, R_SIZE_VALID):
        if f[i] not in (0.0, 1.0):
            raise ValueError(f"report.{REPORT_FEATURES[i]} (index {i}): must be 0 or 1, got {f[i]}")
    if f[F_VALID] < 0.5:  # valid = 0: no monitor report
        return None
    if not (float(f[F_TYPE]).is_integer() and 0 <= f[F_TYPE] < len(AGENT_TYPES)):
        raise ValueError(f"report.type (index {F_TYPE}): must be an integer in 0..{len(AGENT_TYPES) - 1}, got {f[F_TYPE]}")
    if f[R_SIZE_VALID] >= 0.5 and not (f[F_LENGTH] > 0 and f[F_WIDTH] > 0):
        raise ValueError(f"report.length/width (indices {F_LENGTH}, {F_WIDTH}): must be > 0 m, got {f[F_LENGTH]}, {f[F_WIDTH]}")
    return f


def _monitor_features(f: np.ndarray | None, pose, cfg: FeatureConfig) -> np.ndarray:
    """``MONITOR_FEATURES`` of a checked report: fields of a group that is not valid are 0."""
    out = np.zeros(len(MONITOR_FEATURES), np.float32)
    if f is None:
        return out
    xy = _to_frame(f[None, [F_X, F_Y]], pose)[0] / cfg.position_scale
    out[:2] = xy
    if f[R_VELOCITY_VALID] >= 0.5:
        h = f[F_HEADING] - pose[2]
        out[2:5] = [np.cos(h), np.sin(h), f[F_SPEED] / cfg.speed_scale]
    if f[R_SIZE_VALID] >= 0.5:
        out[5:7] = [f[F_LENGTH] / cfg.size_scale, f[F_WIDTH] / cfg.size_scale]
    out[7 + int(f[F_TYPE])] = 1.0
    out[-3:] = [f[R_VELOCITY_VALID], f[R_SIZE_VALID], 1.0]
    return out


@dataclass(frozen=True)
class RouteIndex:
    """The route's centerline (map frame) ready for projection, and the speed limit of the lane
    of each vertex."""

    index: PolylineIndex
    speed_limit: np.ndarray  # [Q] m/s


def route_index(m: MapData, route: np.ndarray) -> RouteIndex | None:
    """:class:`RouteIndex` of ``route`` on ``m`` (None for a route of fewer than 2 points)."""
    route = np.asarray(route, dtype=np.int64)
    if len(route) == 0:
        return None
    joined = route_polyline(m, route)
    if len(joined.points) < 2:
        return None
    return RouteIndex(PolylineIndex(joined.points),
                      np.asarray(m.lane_speed_limit, np.float64)[route[joined.vertex_lanes]])


def _route_features(scene: Scene, xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, pose,
                    cfg: FeatureConfig, route: RouteIndex | None) -> np.ndarray:
    """``[..., 6]`` plan points relative to the route centerline (zeros without a route).

    ``xy`` and ``heading`` are in the scene's frame, as ``route``: progress, offset and heading
    error do not depend on the frame, so the route is indexed once per map and route."""
    out = np.zeros((*xy.shape[:-1], 6))
    if route is None:
        return out
    shape = xy.shape[:-1]
    proj = route.index.project(xy.reshape(-1, 2))
    s0 = route.index.project(np.array([[pose[0], pose[1]]])).s[0]  # the ego at t0
    limit = route.speed_limit[proj.segment].reshape(shape)
    err = heading - proj.heading.reshape(shape)
    out[..., 0] = (proj.s.reshape(shape) - s0) / cfg.position_scale
    out[..., 1] = proj.d.reshape(shape) / cfg.lateral_scale
    out[..., 2], out[..., 3] = np.cos(err), np.sin(err)
    out[..., 4] = limit / cfg.speed_scale
    out[..., 5] = (speed - limit) / cfg.speed_scale
    return out


def _bounds(xy: np.ndarray) -> tuple[float, float, float, float]:
    """``(x_min, y_min, x_max, y_max)`` of points ``[..., 2]`` (one reduction per coordinate: a
    reduction over an axis of length 2 is several times slower)."""
    x, y = xy[..., 0], xy[..., 1]
    return float(x.min()), float(y.min()), float(x.max()), float(y.max())


def _margin_raster(bounds: tuple[float, float, float, float], cfg: FeatureConfig) -> tuple[float, int]:
    """The raster on which the margins of ego-frame points (of :func:`_bounds` ``bounds``) are
    defined: a square around the ego of half size ``max |xy| + 2 margin_clip`` (at most
    ``2 map_radius``), cells of ``margin_resolution``. Returns (half size, cells per side); the
    square's lower corner is ``(-half, -half)``."""
    reach = max(-bounds[0], -bounds[1], bounds[2], bounds[3]) + 2 * cfg.margin_clip
    half = min(reach, 2 * cfg.map_radius)
    return half, math.ceil(2 * half / cfg.margin_resolution)


def _margin_features(scene: Scene, xy: np.ndarray, pose, cfg: FeatureConfig,
                     rings: Rings | None) -> np.ndarray:
    """``[...]`` signed margin (m, positive inside, divided by ``margin_clip``) of ego-frame
    plan points ``xy`` to the drivable-area boundary (``rings``: :func:`drivable_rings` of the
    map, in its frame).

    The margins are those of the raster of :func:`_margin_raster`, but only the part of it
    around the points is built: a cell's margin depends on the cells within the distance cap of
    :func:`sparq.scene.kernels.signed_margin` (``margin_clip`` + 2 cells), so a sub-rectangle on
    the same cells that reaches that far beyond the points (or stops where the full square
    stops) gives the same values at the points (tested against the full raster)."""
    if not cfg.drivable_margin or scene.map.num_lanes == 0 or rings is None:
        return np.zeros(xy.shape[:-1])
    if xy.size == 0:
        return np.zeros(xy.shape[:-1])
    res, clip = cfg.margin_resolution, cfg.margin_clip
    bounds = _bounds(xy)
    half, n = _margin_raster(bounds, cfg)
    cap = math.ceil(clip / res + 0.5) + 1  # signed_margin's distance cap (cells) ...
    pad = cap + 3  # ... and the bilinear neighbours, with room to spare
    # the sub-rectangle's cells [lo, hi) of the square's n x n, per axis
    lo = [min(max(math.floor((bounds[k] + half) / res) - pad, 0), n) for k in (0, 1)]
    hi = [min(max(math.ceil((bounds[k + 2] + half) / res) + pad + 1, 0), n) for k in (0, 1)]
    if hi[0] <= lo[0] or hi[1] <= lo[1]:
        return np.full(xy.shape[:-1], -1.0)  # every point outside the square
    corner_lo = np.array([-half + lo[0] * res, -half + lo[1] * res])
    corner_hi = np.array([-half + hi[0] * res, -half + hi[1] * res])
    area = DrivableArea.from_rings(_rings_near(rings, pose, corner_lo, corner_hi), corner_lo,
                                   np.array([hi[0] - lo[0], hi[1] - lo[1]]), res, clip)
    return area.margin(xy) / clip


@dataclass(frozen=True)
class Rings:
    """Polygons (CSR: ring ``r`` is ``xy[offsets[r]:offsets[r+1]]``) with the bounding circle of
    each ring (``centre [K, 2]``, ``radius [K]``) for culling."""

    xy: np.ndarray
    offsets: np.ndarray
    centre: np.ndarray
    radius: np.ndarray

    @classmethod
    def of(cls, xy: np.ndarray, offsets: np.ndarray) -> Rings:
        xy, offsets = np.asarray(xy, np.float64).reshape(-1, 2), np.asarray(offsets, np.int64)
        counts = np.diff(offsets)
        ring = np.repeat(np.arange(len(counts)), counts)
        lo, hi = np.full((len(counts), 2), np.inf), np.full((len(counts), 2), -np.inf)
        np.minimum.at(lo, ring, xy)
        np.maximum.at(hi, ring, xy)
        centre = np.where(counts[:, None] > 0, 0.5 * (lo + hi), 0.0)
        radius = np.zeros(len(counts))
        np.maximum.at(radius, ring, np.hypot(*(xy - centre[ring]).T))
        return cls(xy, offsets, centre, radius)


def _rings_near(rings: Rings, pose, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rings (moved into the frame of ``pose``) whose bounding circle meets the rectangle
    ``[lo, hi]`` of that frame, as ``(xy, offsets)``: the others cannot mark a cell of it."""
    c = _to_frame(rings.centre, pose)
    gap = np.hypot(*(np.clip(c, lo, hi) - c).T)  # distance of the centre to the rectangle
    near = gap <= rings.radius + 1e-6
    if near.all():
        return _to_frame(rings.xy, pose), rings.offsets
    keep = np.flatnonzero(near & (np.diff(rings.offsets) > 0))
    counts = np.diff(rings.offsets)[keep]
    off = np.zeros(len(keep) + 1, np.int64)
    off[1:] = np.cumsum(counts)
    idx = np.repeat(rings.offsets[keep] - off[:-1], counts) + np.arange(off[-1])
    return _to_frame(rings.xy[idx], pose), off


def _shared_steps(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plans of a trajectory tree share their first steps: for plan states ``t [N, T, C]``, the
    mask ``[N, T]`` of the states that differ from the previous plan's at the same step (the
    first of each run), and for every state the index of its run's first state among those."""
    N, T = t.shape[:2]
    first = np.ones((N, T), bool)
    first[1:] = (t[1:] != t[:-1]).any(axis=-1)
    ids = (np.cumsum(first) - 1).reshape(N, T)
    row = np.maximum.accumulate(np.where(first, np.arange(N)[:, None], 0), axis=0)
    return first, ids[row, np.arange(T)]


def _plan_features(plans: Plans, scene: Scene, pose, cfg: FeatureConfig,
                   maps: MapCache) -> tuple[np.ndarray, np.ndarray]:
    """``[N, T_p, 14]`` plan features without the gaps (the first 14 of PLAN_FEATURES) and the mask."""
    traj, stride = plans.traj, cfg.plan_stride
    if traj.shape[1] <= cfg.plan_horizon:
        raise ValueError(f"plans.traj: needs {cfg.plan_horizon + 1} steps (t0 + plan_horizon), "
                         f"got {traj.shape[1]}")
    mask = np.asarray(plans.mask, bool).copy()
    t = traj[:, stride:cfg.plan_horizon + 1:stride].astype(np.float64)  # steps stride, 2 stride, ...
    xy, heading = t[..., PX:PY + 1], t[..., PHEADING]
    xy_m = _to_frame(xy, pose)
    h = heading - pose[2]
    out = np.empty((*t.shape[:2], len(PLAN_FEATURES) - 2), np.float32)
    out[..., 0:2] = xy_m / cfg.position_scale
    out[..., 2], out[..., 3] = np.cos(h), np.sin(h)
    out[..., 4] = t[..., PSPEED] / cfg.speed_scale
    out[..., 5] = t[..., PACCEL] / cfg.accel_scale
    out[..., 6] = t[..., PCURVATURE] / cfg.curvature_scale
    first, rep = _shared_steps(t)  # the route features of a point shared with the plan before are copied
    out[..., 7:13] = _route_features(scene, xy[first], heading[first], t[..., PSPEED][first], pose, cfg,
                                     maps.route(scene.route))[rep]
    out[..., 13] = _margin_features(scene, xy_m, pose, cfg, maps.rings())
    out[~mask] = 0.0
    return out, mask


@njit(cache=True)
def _nearest_gaps(xy: np.ndarray, t: np.ndarray, pos: np.ndarray, vel: np.ndarray, radius: np.ndarray,
                  ego_r: float) -> np.ndarray:
    """``[N, T]`` smallest clearance ``|xy[n, j] - (pos[m] + vel[m] t[j])| - radius[m] - ego_r``
    over the agents ``m`` (``+inf`` without agents): :func:`gaps_reference` in one pass."""
    N, T, M = xy.shape[0], xy.shape[1], pos.shape[0]
    out = np.full((N, T), np.inf)
    for j in range(T):
        for m in range(M):
            fx, fy = pos[m, 0] + vel[m, 0] * t[j], pos[m, 1] + vel[m, 1] * t[j]
            for n in range(N):
                g = math.hypot(xy[n, j, 0] - fx, xy[n, j, 1] - fy) - radius[m] - ego_r
                if g < out[n, j]:
                    out[n, j] = g
    return out


def gaps_reference(xy: np.ndarray, t: np.ndarray, pos: np.ndarray, vel: np.ndarray, radius: np.ndarray,
                   ego_r: float) -> np.ndarray:
    """Plain numpy version of :func:`_nearest_gaps` (every plan point against every agent)."""
    fut = pos[:, None, :] + vel[:, None, :] * t[None, :, None]  # [M, T, 2]
    d = np.hypot(xy[:, None, :, 0] - fut[None, ..., 0], xy[:, None, :, 1] - fut[None, ..., 1])
    return (d - radius[None, :, None] - ego_r).min(axis=1, initial=np.inf)  # [N, T]


def _gap_features(scene: Scene, f: np.ndarray | None, plans: np.ndarray, pose,
                  cfg: FeatureConfig) -> np.ndarray:
    """``[N, T_p, 2]`` clearance (m, circle approximation, clipped to +-gap_clip and divided by
    it) between each plan point and the nearest perceived agent / the reported agent, the agents
    moved at constant velocity from t0. A plan's own footprint radius is the ego's."""
    N, T = plans.shape[:2]
    out = np.ones((N, T, 2))
    if not cfg.agent_gaps:
        return np.zeros((N, T, 2))
    t = np.arange(1, T + 1) * cfg.plan_stride * scene.dt
    ego_r = 0.5 * np.hypot(scene.ego[-1, LENGTH], scene.ego[-1, WIDTH])
    xy = np.ascontiguousarray(plans[..., :2] * cfg.position_scale)  # the plan features' positions, back in m

    def gap(pos: np.ndarray, vel: np.ndarray, radius: np.ndarray) -> np.ndarray:
        return _nearest_gaps(xy, t, np.ascontiguousarray(pos, dtype=np.float64),
                             np.ascontiguousarray(vel, dtype=np.float64),
                             np.ascontiguousarray(radius, dtype=np.float64), float(ego_r))

    seen = scene.agents_valid[:, -1] if scene.num_agents else np.zeros(0, bool)
    if seen.any():
        a = scene.agents[seen, -1]
        out[..., 0] = gap(_to_frame(a[:, :2], pose), _rotate(a[:, VX:VY + 1], pose),
                          0.5 * np.hypot(a[:, LENGTH], a[:, WIDTH])) / cfg.gap_clip
    if f is not None:  # unknown velocity: taken as standing; unknown size: a point
        h, v = f[F_HEADING], f[F_SPEED] * f[R_VELOCITY_VALID]
        vel = _rotate(np.array([[v * np.cos(h), v * np.sin(h)]]), pose)
        out[..., 1] = gap(_to_frame(f[None, [F_X, F_Y]], pose), vel,
                          np.array([0.5 * np.hypot(f[F_LENGTH], f[F_WIDTH]) * f[R_SIZE_VALID]])) / cfg.gap_clip
    return np.clip(out, -1.0, 1.0)


# ---- the one entry point ------------------------------------------------------------------
class MapCache:
    """The pose-free features of one map, computed on first use and kept while scenes on that map
    arrive (a stream of scenes on one map, or a scene group): the road chunks
    (:func:`road_geometry`), the drivable-area rings and the route indices (the last
    ``MAX_ROUTES`` routes), all in the map's own frame. Keyed by the map's content and the
    feature config: a copy of the map's arrays is kept, so a map edited in place after its first
    use is a new map (the comparison is a memcmp of the arrays, microseconds for a real map)."""

    MAX_ROUTES = 16

    def __init__(self, m: MapData, cfg: FeatureConfig) -> None:
        self.map, self.cfg = m, cfg
        self._content = tuple(np.array(getattr(m, k), copy=True) for k in m.array_names())
        self._road: tuple[RoadGeometry | None] | None = None
        self._rings: Rings | None = None
        self._routes: dict[bytes, RouteIndex | None] = {}
        self.finite_checked = False  # set by the runtime monitor once it has checked the map for NaN/inf

    def matches(self, m: MapData, cfg: FeatureConfig) -> bool:
        if cfg != self.cfg or not isinstance(m, MapData):
            return False
        return all(_equal(c, getattr(m, k)) for c, k in zip(self._content, m.array_names()))

    def road(self) -> RoadGeometry | None:
        if self._road is None:
            self._road = (road_geometry(self.map, self.cfg),)
        return self._road[0]

    def rings(self) -> Rings | None:
        """The drivable area's rings (:func:`drivable_rings`; None for a map without lanes)."""
        if self._rings is None and self.map.num_lanes:
            self._rings = Rings.of(*drivable_rings(self.map))
        return self._rings

    def route(self, route: np.ndarray) -> RouteIndex | None:
        key = np.asarray(route, dtype=np.int64).tobytes()
        if key not in self._routes:
            if len(self._routes) >= self.MAX_ROUTES:
                self._routes.pop(next(iter(self._routes)))
            self._routes[key] = route_index(self.map, route)
        return self._routes[key]


class FeatureCache:
    """Reuse of features between calls: per map (:class:`MapCache`: road chunks, drivable area,
    routes), and per scene and plans (the road-graph and plan features).

    A scene group's K samples share the map, route, lights and plans (only the agents and the
    monitor report differ), so the DataModule computes those parts once per group; a stream of
    scenes on one map (the runtime monitor) reuses the map's part. Entries are keyed by content,
    never by object identity: the key keeps copies of the arrays it was made from (plans,
    route, lights) and the map's entry compares the map's arrays (:class:`MapCache`), so a
    planner that reuses its buffers and edits them in place between calls gets fresh features.
    """

    def __init__(self) -> None:
        self._map: MapCache | None = None
        self.forget_scene()

    def forget_scene(self) -> None:
        """Drop the per-scene entries, keep the map's (what a new scene on the same map reuses)."""
        self._road_key: tuple | None = None
        self._road: tuple[np.ndarray, np.ndarray] | None = None
        self._plans_key: tuple | None = None
        self._plans: tuple[np.ndarray, np.ndarray] | None = None

    def map(self, m: MapData, cfg: FeatureConfig) -> MapCache:
        if self._map is None or not self._map.matches(m, cfg):
            self._map = MapCache(m, cfg)
        return self._map

    def road(self, scene: Scene, pose, cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
        mc = self.map(scene.map, cfg)
        key = (mc, scene.route, scene.light_lane, scene.light_state, pose, cfg)
        if self._road_key is None or not _same(self._road_key, key):
            self._road = _frozen(_road_features(scene, pose, cfg, mc.road()))
            self._road_key = _snapshot(key)
        return self._road

    def plans(self, plans: Plans, scene: Scene, pose, cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
        mc = self.map(scene.map, cfg)
        key = (mc, plans.traj, plans.mask, scene.route, pose, cfg)
        if self._plans_key is None or not _same(self._plans_key, key):
            self._plans = _frozen(_plan_features(plans, scene, pose, cfg, mc))
            self._plans_key = _snapshot(key)
        return self._plans


_SAME_SIZE_UINT = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}


def _equal(a: np.ndarray, b: Any) -> bool:
    """Same dtype, shape and bytes (what a cache key needs: NaN equals the same NaN). Compared as
    unsigned integers of the item's size: ~15 us for 256 plans, where ``array_equal(equal_nan=True)``
    takes ~0.6 ms."""
    if not (isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape):
        return False
    u = _SAME_SIZE_UINT.get(a.dtype.itemsize)
    return bool(np.array_equal(a.view(u), b.view(u))) if u is not None else bool(np.array_equal(a, b))


def _snapshot(key: tuple) -> tuple:
    """The key with its arrays copied (the caller may edit its arrays in place later)."""
    return tuple(np.array(x, copy=True) if isinstance(x, np.ndarray) else x for x in key)


def _same(a: tuple, b: tuple) -> bool:
    """Key ``a`` (a :func:`_snapshot`) equals key ``b``: arrays by content, map caches by identity
    (they compare the map's content themselves), anything else by ``==``."""
    return all(_equal(x, y) if isinstance(x, np.ndarray) else (x is y if isinstance(x, MapCache) else x == y)
               for x, y in zip(a, b))


def _frozen(arrays: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    for a in arrays:
        a.flags.writeable = False
    return arrays


def base_score_features(planner_labels: Any, num_plans: int, cfg: FeatureConfig) -> np.ndarray:
    """``[N, BASE_DIM]`` float32: the planner's score of every plan (see the module docstring)
    from anything with ``robustness [N, 7]``, ``reward [N]`` and ``cls [N]``
    (:class:`sparq.planning.labeller.PlanLabels`)."""
    try:
        rob = np.asarray(planner_labels.robustness, np.float64)
        reward = np.asarray(planner_labels.reward, np.float64)
        cls = np.asarray(planner_labels.cls)
    except AttributeError as e:
        raise TypeError(f"planner_labels: expected the planner's labels of the plans (robustness, reward, cls; "
                        f"sparq.planning.Labeller(scene, plans).labels()), got {type(planner_labels).__name__}") from e
    for name, a, want in (("robustness", rob, (num_plans, NUM_RULES)), ("reward", reward, (num_plans,)),
                          ("cls", cls, (num_plans,))):
        if a.shape != want:
            raise ValueError(f"planner_labels.{name}: shape {a.shape}, expected {want} (one row per plan)")
    if not (np.isfinite(rob).all() and np.isfinite(reward).all()):
        raise ValueError("planner_labels: non-finite robustness or reward")
    if cls.size and (cls.min() < 0 or cls.max() >= NUM_CLASSES):
        raise ValueError(f"planner_labels.cls: classes must be in 0..{NUM_CLASSES - 1}, got {sorted(set(cls.tolist()))[:5]}")
    out = np.zeros((num_plans, BASE_DIM), np.float32)
    out[:, BASE_ROBUSTNESS] = rob / cfg.base_robustness_scale
    out[:, BASE_SATISFIED] = rob > 0.0
    out[:, BASE_REWARD] = (reward - cfg.base_reward_offset) / cfg.base_reward_scale
    out[np.arange(num_plans), BASE_CLASS.start + cls.astype(np.int64)] = 1.0
    return out


def build_features(scene: Scene, report: np.ndarray | Sequence[float] | None, plans: Plans,
                   cfg: FeatureConfig, cache: FeatureCache | None = None,
                   planner_labels: Any = None) -> dict[str, np.ndarray]:
    """Network inputs for one monitored scene (see the module docstring for the layout).

    ``scene``: the perceived scene; ``report``: the ``[10]`` monitor report
    (``sparq.failures.REPORT_FEATURES``; a bare ``[8]`` failure vector is a full report) in the
    scene's frame, or None / valid = 0 for "no report";
    ``plans``: the candidate plans (``traj [N, >= plan_horizon + 1, 6]``) in the scene's frame.
    ``cache`` lets calls on the same scene and plans share their road and plan arrays;
    ``planner_labels``: the planner's labels of the plans on ``scene`` (needed, and only read,
    with ``base_score: rules``).
    """
    pose = _ego_pose(scene)
    cache = cache or FeatureCache()
    ego, ego_mask = _ego_features(scene, pose, cfg)
    agents, agents_mask = _agent_features(scene, pose, cfg)
    road, road_mask = cache.road(scene, pose, cfg)
    plan, plan_mask = cache.plans(plans, scene, pose, cfg)
    report = _check_report(report)  # validates the report first
    monitor = _monitor_features(report, pose, cfg)
    gaps = _gap_features(scene, report, plan, pose, cfg) * plan_mask[:, None, None]
    parts = [plan, gaps.astype(np.float32)]
    if cfg.base_score == "rules":
        if planner_labels is None:
            raise ValueError("planner_labels: this model takes the planner's score of every plan "
                             "(model.features.base_score = rules): pass Labeller(scene, plans).labels()")
        base = base_score_features(planner_labels, plan.shape[0], cfg) * plan_mask[:, None]
        parts.append(np.broadcast_to(base[:, None], (*plan.shape[:2], BASE_DIM)))
    plan = np.concatenate(parts, axis=-1)
    return {"ego": ego, "ego_mask": ego_mask, "agents": agents, "agents_mask": agents_mask,
            "road": road, "road_mask": road_mask, "monitor": monitor,
            "plans": plan, "plans_mask": plan_mask}


# ---- batching -----------------------------------------------------------------------------
def collate(samples: Sequence[Mapping[str, Any]], trim: bool = True) -> dict[str, torch.Tensor]:
    """Stack samples into a batch of tensors.

    With ``trim`` the agent and road-polyline axes are cut to the largest number of valid
    elements in the batch (at least one): padding beyond it is masked anyway, and cutting it
    is the main saving on CPU. Keys other than the inputs (labels, indices) are stacked as is.
    """
    if not samples:
        raise ValueError("collate: empty batch")
    keys = list(samples[0].keys())
    n_agents = n_road = None
    if trim:
        n_agents = max(1, max(int(s["agents_mask"].any(axis=-1).sum()) for s in samples))
        n_road = max(1, max(int(s["road_mask"].any(axis=-1).sum()) for s in samples))
    out: dict[str, torch.Tensor] = {}
    for k in keys:
        vals = [s[k] for s in samples]
        if trim and k in ("agents", "agents_mask"):
            vals = [v[:n_agents] for v in vals]
        elif trim and k in ("road", "road_mask"):
            vals = [v[:n_road] for v in vals]
        if isinstance(vals[0], str):
            out[k] = vals  # type: ignore[assignment]
            continue
        # (one sample: a copy with a batch axis, what np.stack gives at a fraction of its cost)
        out[k] = torch.from_numpy(np.array(vals[0])[None] if len(vals) == 1 else np.stack(vals))
    return out
