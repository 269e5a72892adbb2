"""Plain, loop-based reference of the seven rules and the reward (slow; for tests and benchmarks).

It computes exactly the definitions of :mod:`sparq.planning.rules` and
:mod:`sparq.planning.reward` -- the same clip, the same exact box-box signed distance, the same
rear-end rule, the same route polyline and drivable-area raster (the map's geometric definitions)
-- but plainly: loops over plans, steps, agents and corners; box distances by the separating-axis
test and vertex-to-edge distances over the box polygons; route projections by brute force over
every segment of the route polyline as joined and extended, before the fast path splits its
segments (:func:`sparq.scene.geometry.project_to_polyline`). Nothing is pruned except
agent steps whose centres are so far apart that the boxes' circumscribed circles are more than
``clip`` apart (their distance is then clipped to ``clip`` by definition).
"""

from __future__ import annotations

import math

import numpy as np

from sparq.planning.plans import PHEADING, PSPEED, PX, PY
from sparq.planning.reward import CRITICAL, RISKY, SAFE, RewardConfig
from sparq.planning.rules import NUM_RULES, RouteFrame, RuleConfig, agent_sizes, drivable_area_for, route_frame
from sparq.scene.geometry import DrivableArea, project_to_polyline
from sparq.scene.model import LENGTH, LIGHT_RED, LIGHT_YELLOW, WIDTH, Scene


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


def collision_per_agent(traj: np.ndarray, ego_size: tuple[float, float], futures: np.ndarray,
                        sizes: np.ndarray, active: np.ndarray, cfg: RuleConfig) -> np.ndarray:
    """``[N, A]`` collision robustness, plainly (see :func:`sparq.planning.rules.collision_per_agent`)."""
    N, T = traj.shape[0], traj.shape[1] - 1
    A = len(futures)
    el, ew = ego_size
    out = np.full((N, A), cfg.clip)
    for a in range(A):
        al, aw = float(sizes[a][0]), float(sizes[a][1])
        if not active[a] or al <= 0 or aw <= 0:
            continue
        reach = 0.5 * math.hypot(el, ew) + 0.5 * math.hypot(al, aw)
        for n in range(N):
            dists = []
            first_contact = None
            for t in range(T):
                ex, ey, eh = traj[n, t + 1, PX], traj[n, t + 1, PY], traj[n, t + 1, PHEADING]
                ax, ay, ah = futures[a, t, 0], futures[a, t, 1], futures[a, t, 2]
                if math.hypot(ax - ex, ay - ey) - reach >= cfg.clip:
                    d = cfg.clip  # the boxes are at least clip apart
                else:
                    d = box_signed_distance((ex, ey, eh, el, ew), (ax, ay, ah, al, aw))
                dists.append(d)
                if first_contact is None and d <= 0:
                    first_contact = t
            if cfg.ignore_rear_end and first_contact is not None:
                t = first_contact
                ex, ey, eh = traj[n, t + 1, PX], traj[n, t + 1, PY], traj[n, t + 1, PHEADING]
                ax, ay, ah = futures[a, t, 0], futures[a, t, 1], futures[a, t, 2]
                along = math.cos(eh) * (ax - ex) + math.sin(eh) * (ay - ey)
                beside = math.cos(eh) * (ay - ey) - math.sin(eh) * (ax - ex)
                if (along < -0.5 * el and abs(beside) <= cfg.rear_end_max_lateral_offset
                        and abs(_wrap(ah - eh)) < cfg.rear_end_max_heading_diff):
                    dists = dists[:first_contact]
            value = min(dists) if dists else cfg.clip
            out[n, a] = max(-cfg.clip, min(cfg.clip, value))
    return out


def _project(rf: RouteFrame, points: np.ndarray) -> list[tuple[float, float, float]]:
    """(s, d, route heading) of each point ``[M, 2]``, brute force over every segment of the route
    polyline as joined and extended."""
    poly, cum, heading = rf.poly, rf.cum, rf.vertex_heading
    pr = project_to_polyline(points, poly)
    out = []
    for seg, t, d in zip(pr.segment, pr.t, pr.d):
        s = cum[seg] + t * (cum[seg + 1] - cum[seg])
        h0, h1 = heading[seg], heading[seg + 1]
        out.append((float(s), float(d), _wrap(h0 + _wrap(h1 - h0) * float(t))))
    return out


def _route_lane(rf: RouteFrame, s: float) -> int:
    k = 0
    for j in range(len(rf.lanes)):
        if rf.lane_start_s[j] <= s:
            k = j
    return k


def map_rules(scene: Scene, traj: np.ndarray, cfg: RuleConfig,
              drivable: DrivableArea | None = None) -> np.ndarray:
    """``[N, 6]`` robustness of rules 2..7, plainly."""
    N, T = traj.shape[0], traj.shape[1] - 1
    length, width = float(scene.ego[-1, LENGTH]), float(scene.ego[-1, WIDTH])
    rf = route_frame(scene, cfg)
    area = drivable if drivable is not None else drivable_area_for(scene.map, traj, length, width, cfg)
    horizon = T * float(scene.dt)
    enforced_states = {LIGHT_RED, LIGHT_YELLOW} if cfg.yellow_is_red else {LIGHT_RED}
    bounds = cfg.rule_clips()[1:]
    out = np.zeros((N, NUM_RULES - 1))
    for n in range(N):
        offroad = math.inf
        speed_rule = math.inf
        centre = math.inf
        align = math.inf
        x, y, h, v = traj[n, :, PX], traj[n, :, PY], traj[n, :, PHEADING], traj[n, :, PSPEED]
        centres = _project(rf, np.stack([x, y], axis=1))
        s_centre = [c[0] for c in centres]
        # front bumper: centre arc length + half length along the route tangent
        s_front = [c[0] + 0.5 * length * math.cos(h[t] - c[2]) for t, c in enumerate(centres)]
        for t in range(1, T + 1):
            s, d, rh = centres[t]
            corners = np.array(box_corners(x[t], y[t], h[t], length, width))
            for margin in area.margin(corners):
                offroad = min(offroad, float(margin))
            limit = rf.speed_limit[_route_lane(rf, s)]
            speed_rule = min(speed_rule, limit + cfg.speed_tolerance - v[t])
            centre = min(centre, cfg.centerline_tolerance - abs(d))
            if v[t] > cfg.alignment_min_speed:
                align = min(align, cfg.alignment_tolerance - abs(_wrap(h[t] - rh)))
        light = math.inf
        for k, lane in enumerate(rf.lanes):
            s_stop = rf.lane_end_s[k]
            if s_front[0] >= s_stop:
                continue  # already crossed at t0
            for g in range(len(scene.light_lane)):
                if scene.light_lane[g] != lane:
                    continue
                for t in range(1, T + 1):
                    if int(scene.light_state[g, t]) in enforced_states:
                        light = min(light, s_stop - s_front[t])
        limit0 = rf.speed_limit[_route_lane(rf, s_centre[0])]
        progression = s_centre[T] - s_centre[0] - cfg.progression_factor * limit0 * horizon
        values = (offroad, light, speed_rule, progression, centre, align)
        out[n] = [max(-b, min(b, val)) for val, b in zip(values, bounds)]
    return out


def rule_robustness(scene: Scene, traj: np.ndarray, futures: np.ndarray, cfg: RuleConfig,
                    agents: np.ndarray | None = None) -> np.ndarray:
    """``[N, 7]`` robustness of plans ``traj [N, T+1, 6]`` against ``futures [A, T, 3]`` of the
    scene's agents; ``agents`` (indices) restricts the collision rule to those agents."""
    traj = np.asarray(traj, dtype=np.float64)
    sizes, active = agent_sizes(scene)
    idx = np.arange(len(futures)) if agents is None else np.asarray(agents, np.int64)
    ego_size = (float(scene.ego[-1, LENGTH]), float(scene.ego[-1, WIDTH]))
    col = collision_per_agent(traj, ego_size, futures[idx], sizes[idx], active[idx], cfg)
    out = np.empty((traj.shape[0], NUM_RULES))
    for n in range(traj.shape[0]):
        out[n, 0] = min([cfg.clip] + list(col[n]))
    out[:, 1:] = map_rules(scene, traj, cfg)
    return out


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


__all__ = ["box_signed_distance", "box_corners", "collision_per_agent", "map_rules", "rule_robustness",
           "reward", "classify"]
