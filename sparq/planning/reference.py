"""Plain reference of the seven rules and the reward (slow; for tests and benchmarks).

It computes the definitions of :mod:`sparq.planning.rules` and :mod:`sparq.planning.reward`
from the scene alone, sharing none of the fast path's geometry:

- its own route: the route's lane centerlines joined (duplicate joints and zero-length
  segments dropped) and extended straight by ``route.extension`` m at both ends, as a shapely
  ``LineString``; points are projected with shapely (``line_locate_point``: the exact nearest
  point) and the route heading is interpolated between vertex tangents (the mean direction of
  the two segments at a vertex), as the rules define it;
- exact polygons instead of the raster for the drivable area: every lane strip is the set of
  points within half the lane width of its centerline with flat ends (a shapely buffer), united
  with the map's area polygons; the margin of a point is its exact distance to the boundary of
  that union, positive inside. Gaps narrower than ``2 gap`` between touching strips (the chords
  of concentric arcs leave sub-millimetre slivers, which no raster cell resolves) are closed
  first (:data:`SLIVER_GAP`, part of the reference's definition);
- its own agent sizes (length and width at each agent's last valid history step);
- box distances from shapely where the boxes are apart, the penetration depth (the smallest
  overlap on the four edge normals) where they overlap; only (plan, agent, step) triples whose
  centres are so far apart that the boxes' circumscribed circles are more than ``clip`` apart
  are skipped (their distance is clipped to ``clip`` by definition); the first contact and the
  rear-end waiver plainly per plan. :func:`box_signed_distance` is the scalar loop version.

The fast path reads the drivable area from a raster of ``offroad.raster_resolution`` m cells
(:class:`sparq.scene.geometry.DrivableArea`), so its offroad value may differ from the exact one
here by up to :func:`raster_error_bound`; every other rule agrees to floating-point noise
(:func:`fast_path_tolerance`). The agents' futures are an input: give it those of the plain
reference predictor (:func:`sparq.planning.reference_predict.reference_predict`, as the tests
do), and the comparison with the fast path shares nothing with it but the scene and the configs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from sparq.planning.plans import PHEADING, PSPEED, PX, PY
from sparq.planning.reward import CRITICAL, RISKY, SAFE, RewardConfig
from sparq.planning.rules import NUM_RULES, OFFROAD, RuleConfig
from sparq.scene.model import LENGTH, LIGHT_RED, LIGHT_YELLOW, WIDTH, MapData, Scene

SLIVER_GAP = 0.005  # m: gaps narrower than 2 x this between touching lane strips are closed


def _wrap(a: float) -> float:
    w = math.fmod(a + math.pi, 2.0 * math.pi)
    if w < 0:
        w += 2.0 * math.pi
    w -= math.pi
    return math.pi if w == -math.pi else w


def box_corners(x: float, y: float, heading: float, length: float, width: float) -> list[tuple[float, float]]:
    """The four corners of a box, counter-clockwise: front-left, rear-left, rear-right, front-right."""
    c, s = math.cos(heading), math.sin(heading)
    out = []
    for lx, ly in ((0.5 * length, 0.5 * width), (-0.5 * length, 0.5 * width),
                   (-0.5 * length, -0.5 * width), (0.5 * length, -0.5 * width)):
        out.append((x + c * lx - s * ly, y + s * lx + c * ly))
    return out


def _point_segment_distance(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    abx, aby = b[0] - a[0], b[1] - a[1]
    apx, apy = p[0] - a[0], p[1] - a[1]
    L2 = abx * abx + aby * aby
    t = 0.0 if L2 == 0 else max(0.0, min(1.0, (apx * abx + apy * aby) / L2))
    return math.hypot(apx - t * abx, apy - t * aby)


def box_signed_distance(a: tuple, b: tuple) -> float:
    """Signed distance between boxes ``(x, y, heading, length, width)``: the gap when apart,
    minus the penetration depth when they overlap."""
    pa, pb = box_corners(*a), box_corners(*b)
    # Separating-axis test over the edge normals of both boxes.
    best_sep = -math.inf
    for heading in (a[2], a[2] + 0.5 * math.pi, b[2], b[2] + 0.5 * math.pi):
        ax, ay = math.cos(heading), math.sin(heading)
        proj_a = [x * ax + y * ay for x, y in pa]
        proj_b = [x * ax + y * ay for x, y in pb]
        sep = max(min(proj_b) - max(proj_a), min(proj_a) - max(proj_b))
        best_sep = max(best_sep, sep)
    if best_sep <= 0:
        return best_sep
    gap = math.inf
    for poly, other in ((pa, pb), (pb, pa)):
        for p in poly:
            for k in range(4):
                gap = min(gap, _point_segment_distance(p, other[k], other[(k + 1) % 4]))
    return gap


def agent_sizes(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """``[A, 2]`` (length, width) of each agent at its last valid history step and ``[A]``
    whether it counts (valid at some step), by a plain loop."""
    A, H = scene.agents.shape[:2]
    sizes, active = np.zeros((A, 2)), np.zeros(A, bool)
    for a in range(A):
        for h in range(H - 1, -1, -1):
            if scene.agents_valid[a, h]:
                sizes[a] = scene.agents[a, h, LENGTH], scene.agents[a, h, WIDTH]
                active[a] = True
                break
    return sizes, active


def _corners(x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: float, width: float) -> np.ndarray:
    """``[M, 4, 2]`` corners of boxes (the order of :func:`box_corners`)."""
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    lx = 0.5 * length * np.array([1.0, -1.0, -1.0, 1.0])
    ly = 0.5 * width * np.array([1.0, 1.0, -1.0, -1.0])
    return np.stack([x[:, None] + c * lx - s * ly, y[:, None] + s * lx + c * ly], axis=-1)


def _box_distances(ego: np.ndarray, ego_heading: np.ndarray, agent: np.ndarray,
                   agent_heading: np.ndarray) -> np.ndarray:
    """Signed distance of box pairs given by corners ``[M, 4, 2]``: shapely's polygon distance
    where they are apart, minus the penetration depth (the smallest overlap of their projections
    on the four edge normals) where they touch or overlap."""
    gap = shapely.distance(shapely.polygons(ego), shapely.polygons(agent))
    out = gap.copy()
    touch = np.flatnonzero(gap <= 0)
    if len(touch):
        depth = np.full(len(touch), np.inf)
        for h in (ego_heading[touch], ego_heading[touch] + 0.5 * np.pi, agent_heading[touch],
                  agent_heading[touch] + 0.5 * np.pi):
            axis = np.stack([np.cos(h), np.sin(h)], axis=-1)[:, None, :]
            pa, pb = (ego[touch] * axis).sum(-1), (agent[touch] * axis).sum(-1)  # [M, 4]
            overlap = np.minimum(pa.max(1) - pb.min(1), pb.max(1) - pa.min(1))
            depth = np.minimum(depth, overlap)
        out[touch] = -depth
    return out


def collision_per_agent(traj: np.ndarray, ego_size: tuple[float, float], futures: np.ndarray,
                        sizes: np.ndarray, active: np.ndarray, cfg: RuleConfig) -> np.ndarray:
    """``[N, A]`` collision robustness (see :func:`sparq.planning.rules.collision_per_agent`):
    box distances of every (plan, step) whose boxes can come within ``clip`` (the centres within
    ``clip`` plus both circumradii; the others count as ``clip``), then plainly per plan the
    first contact, the rear-end waiver and the minimum."""
    N, T = traj.shape[0], traj.shape[1] - 1
    A = len(futures)
    el, ew = ego_size
    # the waiver's lateral bound on the follower, where the rules have one (unbounded otherwise)
    max_beside = float(cfg.rear_end_max_lateral_offset)
    out = np.full((N, A), cfg.clip)
    for a in range(A):
        al, aw = float(sizes[a][0]), float(sizes[a][1])
        if not active[a] or al <= 0 or aw <= 0:
            continue
        reach = 0.5 * math.hypot(el, ew) + 0.5 * math.hypot(al, aw)
        ex, ey, eh = traj[:, 1:, PX], traj[:, 1:, PY], traj[:, 1:, PHEADING]  # [N, T]
        ax, ay, ah = (np.broadcast_to(futures[a, :, k][None], (N, T)) for k in range(3))
        dist = np.full((N, T), cfg.clip)
        near = np.hypot(ax - ex, ay - ey) - reach < cfg.clip
        if not near.any():
            continue
        dist[near] = _box_distances(_corners(ex[near], ey[near], eh[near], el, ew), eh[near],
                                    _corners(ax[near], ay[near], ah[near], al, aw), ah[near])
        for n in range(N):
            dists = list(dist[n])
            first_contact = next((t for t in range(T) if dists[t] <= 0), None)
            if cfg.ignore_rear_end and first_contact is not None:
                t = first_contact
                dx, dy = ax[n, t] - ex[n, t], ay[n, t] - ey[n, t]
                along = math.cos(eh[n, t]) * dx + math.sin(eh[n, t]) * dy
                beside = math.cos(eh[n, t]) * dy - math.sin(eh[n, t]) * dx
                if (along < -0.5 * el and abs(beside) <= max_beside
                        and abs(_wrap(ah[n, t] - eh[n, t])) < cfg.rear_end_max_heading_diff):
                    dists = dists[:first_contact]
            value = min(dists) if dists else cfg.clip
            out[n, a] = max(-cfg.clip, min(cfg.clip, value))
    return out


# ---------------------------------------------------------------------------------------------
# route
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RouteLine:
    """The route as one extended polyline; arc length ``s`` is measured from the route start."""

    xy: np.ndarray  # [P, 2] vertices, extensions included
    cum: np.ndarray  # [P] arc length of each vertex from the route start (negative before it)
    vertex_heading: np.ndarray  # [P]
    line: shapely.LineString
    extension: float
    lanes: list[int]
    lane_start_s: list[float]  # arc length of each route lane's first point
    lane_end_s: list[float]  # arc length of each route lane's last point (its stop line)
    speed_limit: list[float]

    @classmethod
    def build(cls, m: MapData, route: np.ndarray, extension: float) -> RouteLine:
        points: list[tuple[float, float]] = []
        first: list[int] = []
        last: list[int] = []
        for lane in route:
            lane_points = [(float(x), float(y)) for x, y in m.lane(int(lane))]
            if points and math.dist(points[-1], lane_points[0]) < 1e-6:
                first.append(len(points) - 1)  # joined: the lane starts at the joint
                lane_points = lane_points[1:]
            else:
                first.append(len(points))
            points += lane_points
            last.append(len(points) - 1)
        # zero-length segments are dropped (a lane's points keep their positions)
        keep, index = [], []
        for i, p in enumerate(points):
            if keep and math.dist(keep[-1], p) <= 1e-9:
                index.append(len(keep) - 1)
                continue
            index.append(len(keep))
            keep.append(p)
        if len(keep) < 2:
            raise ValueError("the scene's route has fewer than two distinct points")
        cum = [0.0]
        for a, b in zip(keep[:-1], keep[1:]):
            cum.append(cum[-1] + math.dist(a, b))

        def unit(a, b):
            d = math.dist(a, b)
            return ((b[0] - a[0]) / d, (b[1] - a[1]) / d)

        u0, u1 = unit(keep[0], keep[1]), unit(keep[-2], keep[-1])
        before = (keep[0][0] - extension * u0[0], keep[0][1] - extension * u0[1])
        after = (keep[-1][0] + extension * u1[0], keep[-1][1] + extension * u1[1])
        xy = np.array([before, *keep, after]) if extension > 0 else np.array(keep)
        cum_all = np.array([-extension, *cum, cum[-1] + extension]) if extension > 0 else np.array(cum)
        seg = [math.atan2(b[1] - a[1], b[0] - a[0]) for a, b in zip(xy[:-1], xy[1:])]
        vh = []
        for i in range(len(xy)):
            h_in, h_out = seg[max(i - 1, 0)], seg[min(i, len(seg) - 1)]
            vh.append(math.atan2(math.sin(h_in) + math.sin(h_out), math.cos(h_in) + math.cos(h_out)))
        return cls(xy=xy, cum=cum_all, vertex_heading=np.array(vh), line=shapely.LineString(xy),
                   extension=float(extension) if extension > 0 else 0.0, lanes=[int(r) for r in route],
                   lane_start_s=[cum[index[i]] for i in first], lane_end_s=[cum[index[i]] for i in last],
                   speed_limit=[float(m.lane_speed_limit[int(r)]) for r in route])

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arc length, signed lateral offset (left positive) and route heading of points ``[M, 2]``
        at their nearest point on the route."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        geoms = shapely.points(pts)
        along = shapely.line_locate_point(self.line, geoms)  # from the first (extension) vertex
        dist = shapely.distance(self.line, geoms)
        s = along + self.cum[0]
        seg = np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.xy) - 2)
        a, b = self.xy[seg], self.xy[seg + 1]
        t = np.clip((s - self.cum[seg]) / (self.cum[seg + 1] - self.cum[seg]), 0.0, 1.0)
        cross = (b[:, 0] - a[:, 0]) * (pts[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (pts[:, 0] - a[:, 0])
        d = np.where(cross >= 0, dist, -dist)
        h0, h1 = self.vertex_heading[seg], self.vertex_heading[seg + 1]
        heading = np.array([_wrap(x + _wrap(y - x) * w) for x, y, w in zip(h0, h1, t)])
        return s, d, heading

    def lane_at(self, s: float) -> int:
        """Position in the route of the lane at arc length ``s`` (the last lane starting at or
        before it; the first lane before the route start)."""
        k = 0
        for j, start in enumerate(self.lane_start_s):
            if start <= s:
                k = j
        return k


# ---------------------------------------------------------------------------------------------
# drivable area
# ---------------------------------------------------------------------------------------------
def drivable_polygon(m: MapData, gap: float = SLIVER_GAP, pad: float = 0.0) -> shapely.Geometry:
    """The drivable area as one exact (multi)polygon: the union of every lane strip (points
    within half the lane width of the centerline, flat ends) and every area polygon of at least
    3 vertices; with ``gap > 0`` gaps narrower than ``2 gap`` are closed (a morphological
    closing); with ``pad > 0`` grown by ``pad`` (the points within ``pad`` of the union)."""
    parts = []
    for i in range(m.num_lanes):
        c = m.lane(i)
        if len(c) >= 2:
            parts.append(shapely.LineString(c).buffer(0.5 * float(m.lane_width[i]), cap_style="flat"))
    for k in range(len(m.area_offsets) - 1):
        ring = m.area_xy[m.area_offsets[k]:m.area_offsets[k + 1]]
        if len(ring) >= 3:
            parts.append(shapely.make_valid(shapely.Polygon(ring)))
    area = shapely.union_all(parts)
    if gap > 0:
        area = area.buffer(gap, join_style="mitre").buffer(-gap, join_style="mitre")
    if pad > 0:
        area = area.buffer(pad)
    return area


class ExactMargin:
    """Signed distance (m, positive inside) of points to the boundary of a drivable polygon,
    clipped to ``+-clip``: the nearest boundary segment from an R-tree, the side from the
    polygon itself."""

    def __init__(self, area: shapely.Geometry, clip: float) -> None:
        self.area = area
        shapely.prepare(area)
        xy, ring = shapely.get_coordinates(shapely.get_parts(area.boundary), return_index=True)
        same = ring[1:] == ring[:-1]
        self.segments = shapely.linestrings(np.stack([xy[:-1][same], xy[1:][same]], axis=1))
        self.tree = shapely.STRtree(self.segments)
        self.clip = float(clip)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        geoms = shapely.points(pts)
        _, dist = self.tree.query_nearest(geoms, return_distance=True, all_matches=False)
        inside = shapely.contains_xy(self.area, pts[:, 0], pts[:, 1])
        return np.clip(np.where(inside, dist, -dist), -self.clip, self.clip)


def raster_error_bound(resolution: float) -> float:
    """How far the fast path's drivable-area margin can lie from the exact one, from the
    raster's construction (:class:`sparq.scene.geometry.DrivableArea`): a cell is inside when
    its centre is; a centre's value, the distance to the nearest centre of the other kind less
    half a cell, lies within ``[-h/2, (sqrt 2 - 1/2) h]`` of its exact signed distance (that
    centre is no nearer than the boundary, and one lies within ``sqrt 2 h`` beyond it); bilinear
    interpolation of a 1-Lipschitz function adds at most ``h / sqrt 2``. In all
    ``(3 / sqrt 2 - 1/2) h``, 0.41 m for 0.25 m cells."""
    return (1.5 * math.sqrt(2.0) - 0.5) * float(resolution)


def fast_path_tolerance(cfg: RuleConfig) -> np.ndarray:
    """``[7]`` the largest difference allowed between the fast path's robustness and this
    reference's, per rule: :func:`raster_error_bound` plus the raster's pad (cells within the
    pad of the union count as inside) for offroad, 1e-6 (floating-point noise of the same
    formulas) for the others."""
    tol = np.full(NUM_RULES, 1e-6)
    tol[OFFROAD] = raster_error_bound(cfg.raster_resolution) + cfg.raster_pad
    return tol


def map_rules(scene: Scene, traj: np.ndarray, cfg: RuleConfig, route: RouteLine | None = None,
              margin: ExactMargin | None = None, gap: float = SLIVER_GAP) -> np.ndarray:
    """``[N, 6]`` robustness of rules 2..7, plainly."""
    N, T = traj.shape[0], traj.shape[1] - 1
    length, width = float(scene.ego[-1, LENGTH]), float(scene.ego[-1, WIDTH])
    route = RouteLine.build(scene.map, scene.route, cfg.route_extension) if route is None else route
    if margin is None:  # the exact union: the raster's pad is part of its error, not of the definition
        margin = ExactMargin(drivable_polygon(scene.map, gap), cfg.clip)
    horizon = T * float(scene.dt)
    enforced_states = {LIGHT_RED, LIGHT_YELLOW} if cfg.yellow_is_red else {LIGHT_RED}
    bounds = cfg.rule_clips()[1:]
    # the geometric look-ups of every plan step at once
    s_all, d_all, rh_all = (a.reshape(N, T + 1) for a in route.project(traj[:, :, PX:PY + 1].reshape(-1, 2)))
    corners = np.array([[box_corners(*traj[n, t, [PX, PY, PHEADING]], length, width) for t in range(1, T + 1)]
                        for n in range(N)]).reshape(N, T, 4, 2)
    corner_margin = margin(corners.reshape(-1, 2)).reshape(N, T, 4)
    out = np.zeros((N, NUM_RULES - 1))
    for n in range(N):
        offroad = speed_rule = centre = align = math.inf
        h, v = traj[n, :, PHEADING], traj[n, :, PSPEED]
        # front bumper: centre arc length + half length along the route tangent
        s_front = [s_all[n, t] + 0.5 * length * math.cos(h[t] - rh_all[n, t]) for t in range(T + 1)]
        for t in range(1, T + 1):
            s, d, rh = s_all[n, t], d_all[n, t], rh_all[n, t]
            offroad = min(offroad, float(corner_margin[n, t - 1].min()))
            limit = route.speed_limit[route.lane_at(s)]
            speed_rule = min(speed_rule, limit + cfg.speed_tolerance - v[t])
            centre = min(centre, cfg.centerline_tolerance - abs(d))
            if v[t] > cfg.alignment_min_speed:
                align = min(align, cfg.alignment_tolerance - abs(_wrap(h[t] - rh)))
        light = math.inf
        for k, lane in enumerate(route.lanes):
            s_stop = route.lane_end_s[k]
            if s_front[0] >= s_stop:
                continue  # already crossed at t0
            for g in range(len(scene.light_lane)):
                if scene.light_lane[g] != lane:
                    continue
                for t in range(1, T + 1):
                    if int(scene.light_state[g, t]) in enforced_states:
                        light = min(light, s_stop - s_front[t])
        limit0 = route.speed_limit[route.lane_at(s_all[n, 0])]
        progression = s_all[n, T] - s_all[n, 0] - cfg.progression_factor * limit0 * horizon
        values = (offroad, light, speed_rule, progression, centre, align)
        out[n] = [max(-b, min(b, val)) for val, b in zip(values, bounds)]
    return out


def _rear_end(ex: float, ey: float, eh: float, ego_length: float, ax: float, ay: float, ah: float,
              cfg: RuleConfig, behind_centre: bool) -> bool:
    along = math.cos(eh) * (ax - ex) + math.sin(eh) * (ay - ey)
    beside = math.cos(eh) * (ay - ey) - math.sin(eh) * (ax - ex)
    limit = 0.0 if behind_centre else -0.5 * ego_length
    return (along < limit and abs(beside) <= cfg.rear_end_max_lateral_offset
            and abs(_wrap(ah - eh)) < cfg.rear_end_max_heading_diff)


def waived_overlaps(scene: Scene, cfg: RuleConfig) -> np.ndarray:
    """``[A]`` agents in a rear-end overlap with the ego at t0, plainly: walk back from t0 over
    the overlapping history steps; a valid, free step before them makes the first of them the
    first contact (centre behind the ego's rear edge), otherwise the start is unknown (centre
    behind the ego's centre at the earliest overlapping step)."""
    A, H = scene.agents_valid.shape
    out = np.zeros(A, bool)
    if not cfg.ignore_rear_end:
        return out

    def overlap(a: int, k: int) -> bool:
        e, g = scene.ego[k], scene.agents[a, k]
        return bool(scene.agents_valid[a, k]) and box_signed_distance(
            (e[0], e[1], e[2], e[LENGTH], e[WIDTH]), (g[0], g[1], g[2], g[LENGTH], g[WIDTH])) <= 0.0

    for a in range(A):
        if not overlap(a, H - 1):
            continue
        k = H - 1
        while k > 0 and overlap(a, k - 1):
            k -= 1
        known = k > 0 and bool(scene.agents_valid[a, k - 1])
        e, g = scene.ego[k], scene.agents[a, k]
        out[a] = _rear_end(e[0], e[1], e[2], e[LENGTH], g[0], g[1], g[2], cfg, behind_centre=not known)
    return out


def collision_after_overlap(traj: np.ndarray, ego_size: tuple[float, float], future: np.ndarray,
                            size: tuple[float, float], cfg: RuleConfig) -> np.ndarray:
    """``[N]`` collision robustness against an agent in a waived overlap at t0, plainly: the
    plan's first run of overlapping steps does not count, then the first-contact rule."""
    el, ew = ego_size
    out = np.empty(traj.shape[0])
    for n in range(traj.shape[0]):
        d = [box_signed_distance((traj[n, t, PX], traj[n, t, PY], traj[n, t, PHEADING], el, ew),
                                 (future[t - 1, 0], future[t - 1, 1], future[t - 1, 2], size[0], size[1]))
             for t in range(1, traj.shape[1])]
        t = 0
        while t < len(d) and d[t] <= 0.0:
            t += 1
        rest = []
        for k in range(t, len(d)):
            if d[k] <= 0.0 and _rear_end(traj[n, k + 1, PX], traj[n, k + 1, PY], traj[n, k + 1, PHEADING], el,
                                         future[k, 0], future[k, 1], future[k, 2], cfg, behind_centre=False):
                break
            rest.append(d[k])
            if d[k] <= 0.0:
                rest.extend(d[k + 1:])
                break
        out[n] = max(-cfg.clip, min(cfg.clip, min(rest) if rest else cfg.clip))
    return out


def _collision_columns(scene: Scene, traj: np.ndarray, futures: np.ndarray, cfg: RuleConfig) -> np.ndarray:
    """``[N, A]`` collision robustness against every agent, the waived overlaps at t0 included."""
    sizes, active = agent_sizes(scene)
    ego_size = (float(scene.ego[-1, LENGTH]), float(scene.ego[-1, WIDTH]))
    futures = np.asarray(futures, np.float64)
    col = collision_per_agent(traj, ego_size, futures, sizes, active, cfg)
    for a in np.flatnonzero(waived_overlaps(scene, cfg) & active):
        col[:, a] = collision_after_overlap(traj, ego_size, futures[a], tuple(sizes[a]), cfg)
    return col


def rule_robustness(scene: Scene, traj: np.ndarray, futures: np.ndarray, cfg: RuleConfig,
                    agents: np.ndarray | None = None, gap: float = SLIVER_GAP) -> np.ndarray:
    """``[N, 7]`` robustness of plans ``traj [N, T+1, 6]`` against ``futures [A, T, 3]`` of the
    scene's agents; ``agents`` (indices) restricts the collision rule to those agents; ``gap``:
    see :func:`drivable_polygon`."""
    traj = np.asarray(traj, dtype=np.float64)
    idx = np.arange(len(futures)) if agents is None else np.asarray(agents, np.int64)
    col = _collision_columns(scene, traj, futures, cfg)[:, idx]
    out = np.empty((traj.shape[0], NUM_RULES))
    for n in range(traj.shape[0]):
        out[n, 0] = min([cfg.clip] + list(col[n]))
    out[:, 1:] = map_rules(scene, traj, cfg, gap=gap)
    return out


@dataclass(frozen=True, eq=False)
class ReferenceLabels:
    """Labels of ``N`` plans (all evaluated) by the reference."""

    robustness: np.ndarray  # [N, 7]
    collision_per_agent: np.ndarray  # [N, A]
    reward: np.ndarray  # [N]
    cls: np.ndarray  # [N] int8
    candidate: int  # highest reward (ties: lowest index)


def label_plans(scene: Scene, traj: np.ndarray, futures: np.ndarray, rules: RuleConfig,
                rewards: RewardConfig, gap: float = SLIVER_GAP) -> ReferenceLabels:
    """Robustness (per rule and per agent), reward, class and candidate of plans ``traj [N, T+1, 6]``
    against every agent's future ``futures [A, T, 3]``, plainly."""
    traj = np.asarray(traj, dtype=np.float64)
    col = _collision_columns(scene, traj, futures, rules)
    rob = np.empty((traj.shape[0], NUM_RULES))
    rob[:, 0] = [min([rules.clip] + list(row)) for row in col]
    rob[:, 1:] = map_rules(scene, traj, rules, gap=gap)
    r = reward(rob, rewards)
    best = 0
    for n in range(len(r)):
        if r[n] > r[best]:
            best = n
    return ReferenceLabels(robustness=rob, collision_per_agent=col, reward=r, cls=classify(r, rewards),
                           candidate=best)


def reward(robustness: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """Reward of each robustness vector ``[..., 7]``, plainly."""
    rho = np.asarray(robustness, dtype=np.float64)
    flat = rho.reshape(-1, NUM_RULES)
    out = np.empty(len(flat))
    for n, row in enumerate(flat):
        total = 0.0
        for i in range(NUM_RULES):  # i = 0 is rule 1, weight base^7
            if row[i] > 0:
                total += cfg.base ** (NUM_RULES - i)
        total += sum(math.tanh(cfg.scales[i] * row[i]) for i in range(NUM_RULES)) / NUM_RULES
        out[n] = total
    return out.reshape(rho.shape[:-1])


def classify(r: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """Class index of each reward, plainly."""
    r = np.asarray(r, dtype=np.float64)
    out = np.empty(r.shape, np.int8)
    for idx, value in np.ndenumerate(r):
        if value > cfg.safe_above:
            out[idx] = SAFE
        elif value < cfg.critical_below:
            out[idx] = CRITICAL
        else:
            out[idx] = RISKY
    return out


__all__ = ["box_signed_distance", "box_corners", "agent_sizes", "collision_per_agent", "RouteLine",
           "SLIVER_GAP", "drivable_polygon", "ExactMargin", "raster_error_bound", "fast_path_tolerance", "map_rules",
           "rule_robustness", "ReferenceLabels", "label_plans", "reward", "classify"]
