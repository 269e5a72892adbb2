"""Plain reference of the agent predictor (SPEC section 4; slow; for tests and benchmarks).

It computes the futures that :mod:`sparq.planning.predict` defines from the scene and the
predictor's settings alone, sharing none of the fast path's geometry (no lane index or
KD-tree, no lane graph or successor chains, no compiled kernel): every segment of every lane is
searched by brute force, and every agent and every step is its own loop iteration.

The definitions, for an agent with its t0 state (its last valid history state, carried to t0 at
constant velocity when it is not valid at t0):

- a static object stays where it is; pedestrians and cyclists move at constant velocity with
  their heading held; so does a vehicle slower than ``lane_keep_min_speed``, one with no lane
  match, and every vehicle on a map without lanes;
- lane match: the candidates are the agent's *projections* on each lane's centerline: the foot
  of the perpendicular on a segment (foot parameter in ``[0, 1]``), or an interior vertex where
  the agent lies in the wedge outside the corner (past the end of the segment before the vertex
  and before the start of the segment after it). An agent before a lane's first vertex or past
  its last one has no projection there ("the projection lies within the lane"; 1e-9 of the
  segment's length is allowed at the two ends). A candidate counts when its distance is at most
  ``lane_max_offset`` and the heading of its segment differs from the agent's by at most
  ``lane_max_heading_error``; the one with the smallest ``distance + lane_heading_weight *
  heading difference`` wins (ties: the lowest lane index, then the earliest segment). The
  agent's arc length ``s0`` is the lane's arc length at the foot, its offset ``d0`` the signed
  distance (left of the segment positive). Zero-length segments (no direction) are skipped;
- its path: the matched lane, then again and again the *straightest* successor of the last lane
  (the smallest absolute change from the last lane's last-segment heading to the successor's
  first-segment heading; ties: the lowest lane index) while the path is shorter than the
  matched lane's length plus ``successor_lookahead`` and holds fewer than
  ``successor_max_lanes`` lanes; the lanes' centerlines joined, a point within 1e-6 m of the
  previous one dropped;
- at time ``t`` after t0 it is at arc length ``s0 + v t`` on the path (``v`` its speed), straight
  along the first or last segment beyond the path's ends; its heading is the path's tangent
  there: the tangents at the two ends of the segment (at a vertex, the normalised sum of the
  unit directions of the two segments meeting there; at the path's ends, the end segment's)
  interpolated linearly in arc length and normalised; its position is the path point moved by
  ``d0 exp(-t / offset_time_constant)`` along the left normal of that heading.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from sparq.scene.model import HEADING, STATIC, VEHICLE, VX, VY, X, Y, MapData, Scene

JOIN = 1e-6  # m: a path point this close to the previous one is dropped
END_SLACK = 1e-9  # of a segment's length: an agent this little past a lane's end still projects onto it


class PredictorSettings(Protocol):
    """The settings the reference reads (those of ``conf/planner/predictor.yaml``)."""

    horizon_steps: int
    dt: float
    lane_max_offset: float
    lane_max_heading_error: float
    lane_heading_weight: float
    offset_time_constant: float
    lane_keep_min_speed: float
    successor_lookahead: float
    successor_max_lanes: int


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _distinct_points(points: np.ndarray) -> list[tuple[float, float]]:
    """The polyline's points with each point that repeats the previous one dropped."""
    out: list[tuple[float, float]] = []
    for x, y in points:
        p = (float(x), float(y))
        if not out or math.dist(out[-1], p) > JOIN:
            out.append(p)
    return out


@dataclass(frozen=True)
class LaneSegments:
    """Every non-degenerate centerline segment of a map, lane by lane, as flat arrays."""

    start: np.ndarray  # [S, 2]
    end: np.ndarray  # [S, 2]
    lane: np.ndarray  # [S] lane index
    s_start: np.ndarray  # [S] the lane's arc length at the segment's start
    first: np.ndarray  # [S] bool: the lane's first segment
    last: np.ndarray  # [S] bool: the lane's last segment

    @classmethod
    def of_map(cls, m: MapData) -> LaneSegments:
        start, end, lane, s_start, first, last = [], [], [], [], [], []
        for i in range(m.num_lanes):
            pts = m.lane(i)
            segs = [(pts[k], pts[k + 1]) for k in range(len(pts) - 1)
                    if math.dist(pts[k], pts[k + 1]) > 0.0]
            s = 0.0
            for k, (a, b) in enumerate(segs):
                start.append(a)
                end.append(b)
                lane.append(i)
                s_start.append(s)
                first.append(k == 0)
                last.append(k == len(segs) - 1)
                s += math.dist(a, b)
        return cls(start=np.array(start, float).reshape(-1, 2), end=np.array(end, float).reshape(-1, 2),
                   lane=np.array(lane, np.int64), s_start=np.array(s_start, float),
                   first=np.array(first, bool), last=np.array(last, bool))


def match_lane(segments: LaneSegments, x: float, y: float, heading: float,
               cfg: PredictorSettings) -> tuple[int, float, float] | None:
    """``(lane, s0, d0)`` of the agent at ``(x, y)`` heading ``heading``, or None (see the module
    docstring): brute force over every segment of the map."""
    a, b = segments.start, segments.end
    if len(a) == 0:
        return None
    ab = b - a
    ap = np.array([x, y]) - a
    length = np.hypot(ab[:, 0], ab[:, 1])
    t = (ap[:, 0] * ab[:, 0] + ap[:, 1] * ab[:, 1]) / length ** 2  # foot parameter, unclamped
    same_lane_before = np.r_[False, segments.lane[1:] == segments.lane[:-1]]
    same_lane_after = np.r_[segments.lane[:-1] == segments.lane[1:], False]
    t_before = np.r_[np.nan, t[:-1]]  # the previous segment's parameter (same lane only, see below)
    t_after = np.r_[t[1:], np.nan]
    perpendicular = (t >= 0.0) & (t <= 1.0)
    at_ends = (segments.first & (t < 0.0) & (t >= -END_SLACK)) | (segments.last & (t > 1.0) & (t <= 1.0 + END_SLACK))
    # the wedge outside a corner: past the previous segment's end and before this one's start (or
    # past this one's end and before the next one's start): the vertex is the projection
    wedge = ((t < 0.0) & same_lane_before & (t_before > 1.0)) | ((t > 1.0) & same_lane_after & (t_after < 0.0))
    projection = perpendicular | at_ends | wedge
    tc = np.clip(t, 0.0, 1.0)
    foot = a + tc[:, None] * ab
    dist = np.hypot(x - foot[:, 0], y - foot[:, 1])
    seg_heading = np.arctan2(ab[:, 1], ab[:, 0])
    herr = np.array([abs(_wrap(heading - h)) for h in seg_heading])
    ok = projection & (dist <= cfg.lane_max_offset) & (herr <= cfg.lane_max_heading_error)
    if not ok.any():
        return None
    cost = np.where(ok, dist + cfg.lane_heading_weight * herr, np.inf)
    j = int(np.argmin(cost))  # the first minimum: lowest lane, then earliest segment
    side = 1.0 if ab[j, 0] * ap[j, 1] - ab[j, 1] * ap[j, 0] >= 0 else -1.0
    return int(segments.lane[j]), float(segments.s_start[j] + tc[j] * length[j]), float(side * dist[j])


def _lane_length(m: MapData, lane: int) -> float:
    pts = m.lane(lane)
    return sum(math.dist(pts[k], pts[k + 1]) for k in range(len(pts) - 1))


def _segment_heading(p: np.ndarray, q: np.ndarray) -> float:
    return math.atan2(float(q[1] - p[1]), float(q[0] - p[0]))


def lane_path(m: MapData, lane: int, cfg: PredictorSettings) -> list[int]:
    """The lanes of the path that starts on ``lane``: its straightest successors, see the module
    docstring."""
    lanes = [int(lane)]
    total = _lane_length(m, lane)
    need = total + cfg.successor_lookahead
    while total < need and len(lanes) < int(cfg.successor_max_lanes):
        succ = [int(s) for s in m.successors(lanes[-1])]
        if not succ:
            break
        tail = m.lane(lanes[-1])
        end_heading = _segment_heading(tail[-2], tail[-1])

        def turn(s: int) -> tuple[float, int]:
            head = m.lane(s)
            return abs(_wrap(_segment_heading(head[0], head[1]) - end_heading)), s

        nxt = min(succ, key=turn)
        lanes.append(nxt)
        total += _lane_length(m, nxt)
    return lanes


@dataclass(frozen=True)
class Path:
    """A polyline with its arc length and vertex tangents."""

    points: list[tuple[float, float]]
    cum: list[float]  # arc length of each point
    tangents: list[tuple[float, float]]  # unit tangent at each point

    @classmethod
    def of_lanes(cls, m: MapData, lanes: list[int]) -> Path:
        points = _distinct_points(np.concatenate([m.lane(ln) for ln in lanes], axis=0))
        cum = [0.0]
        units = []
        for p, q in zip(points[:-1], points[1:]):
            d = math.dist(p, q)
            cum.append(cum[-1] + d)
            units.append(((q[0] - p[0]) / d, (q[1] - p[1]) / d))
        tangents = []
        for i in range(len(points)):
            u_in, u_out = units[max(i - 1, 0)], units[min(i, len(units) - 1)]
            tx, ty = u_in[0] + u_out[0], u_in[1] + u_out[1]
            n = math.hypot(tx, ty)
            tangents.append((tx / n, ty / n))
        return cls(points=points, cum=cum, tangents=tangents)

    def at(self, s: float) -> tuple[float, float, float]:
        """Point ``(x, y)`` and tangent heading at arc length ``s`` (straight beyond the ends)."""
        j = min(max(bisect.bisect_right(self.cum, s) - 1, 0), len(self.points) - 2)
        (px, py), (qx, qy) = self.points[j], self.points[j + 1]
        seg = self.cum[j + 1] - self.cum[j]
        along = s - self.cum[j]
        x, y = px + along * (qx - px) / seg, py + along * (qy - py) / seg
        w = min(max(along / seg, 0.0), 1.0)
        (ax, ay), (bx, by) = self.tangents[j], self.tangents[j + 1]
        tx, ty = ax + w * (bx - ax), ay + w * (by - ay)
        return x, y, math.atan2(ty, tx)


def state_at_t0(scene: Scene, agent: int) -> tuple[float, float, float, float, float]:
    """``(x, y, heading, vx, vy)`` of an agent at t0: its last valid history state, carried
    to t0 at constant velocity (an agent never valid keeps its t0 row)."""
    H = scene.agents.shape[1]
    last = H - 1
    for h in range(H - 1, -1, -1):
        if scene.agents_valid[agent, h]:
            last = h
            break
    st = scene.agents[agent, last]
    gap = (H - 1 - last) * float(scene.dt)
    return (float(st[X]) + gap * float(st[VX]), float(st[Y]) + gap * float(st[VY]), float(st[HEADING]),
            float(st[VX]), float(st[VY]))


def reference_predict(scene: Scene, cfg: PredictorSettings) -> np.ndarray:
    """Futures ``[A, T, 3]`` (x, y, heading) of every agent of ``scene`` at the ``T =
    horizon_steps`` steps after t0, by the definitions of the module docstring."""
    A, T = scene.num_agents, int(cfg.horizon_steps)
    out = np.empty((A, T, 3))
    segments = LaneSegments.of_map(scene.map)
    paths: dict[int, Path] = {}
    for a in range(A):
        x, y, heading, vx, vy = state_at_t0(scene, a)
        speed = math.hypot(vx, vy)
        kind = int(scene.agents_type[a])
        match = None
        if kind == VEHICLE and speed >= cfg.lane_keep_min_speed:
            match = match_lane(segments, x, y, heading, cfg)
        if match is not None:
            lane, s0, d0 = match
            if lane not in paths:
                paths[lane] = Path.of_lanes(scene.map, lane_path(scene.map, lane, cfg))
        for k in range(T):
            t = (k + 1) * float(cfg.dt)
            if kind == STATIC:
                out[a, k] = x, y, heading
            elif match is None:
                out[a, k] = x + vx * t, y + vy * t, heading
            else:
                cx, cy, h = paths[lane].at(s0 + speed * t)
                d = d0 * math.exp(-t / cfg.offset_time_constant)
                out[a, k] = cx - d * math.sin(h), cy + d * math.cos(h), h
    return out


__all__ = ["PredictorSettings", "LaneSegments", "match_lane", "lane_path", "Path", "state_at_t0",
           "reference_predict"]
