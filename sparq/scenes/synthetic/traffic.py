"""Traffic of the synthetic world: who is where at the start of the warm-up, and how they move.

:func:`populate` places the ego and the other bodies on a built :class:`~.maps.World`
(vehicles by lane density with realistic classes and sizes, a leader/follower of the ego, slow
and lane-changing vehicles, double-parked and kerb-parked vehicles, cyclists at the right edge,
pedestrians on sidewalks, at crosswalks and jaywalking, static objects at the kerb).
:func:`simulate` runs the warm-up and the history window: IDM bodies through
:class:`~.idm.IDMSimulation`, pedestrians and parked bodies at constant speed, then turns arc
lengths into states ``x, y, heading, vx, vy, length, width`` with velocities from central
differences of the positions (so positions and velocities agree step to step).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sparq.scene.model import CYCLIST, LIGHT_GREEN, PEDESTRIAN, STATIC, VEHICLE
from sparq.scenes.synthetic.config import SyntheticConfig, pick
from sparq.scenes.synthetic.idm import BLOCKED, IDMBodies, IDMSimulation
from sparq.scenes.synthetic.maps import TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT, Crossing, World
from sparq.scenes.synthetic.paths import PathSet

# Overlap-resolution priority (lower is kept first).
PRIO_EGO, PRIO_KEY, PRIO_VEHICLE, PRIO_SMALL, PRIO_PED, PRIO_STATIC = range(6)


@dataclass
class Bodies:
    """Every simulated body of a scene (python lists while placing; body 0 is the ego)."""

    kind: list[int] = field(default_factory=list)
    path: list[int] = field(default_factory=list)
    s: list[float] = field(default_factory=list)  # arc length at simulation time 0
    v: list[float] = field(default_factory=list)
    v_des: list[float] = field(default_factory=list)
    length: list[float] = field(default_factory=list)
    width: list[float] = field(default_factory=list)
    d: list[float] = field(default_factory=list)  # constant lateral offset from the path
    idm: list[bool] = field(default_factory=list)
    parked: list[bool] = field(default_factory=list)
    max_accel: list[float] = field(default_factory=list)
    headway: list[float] = field(default_factory=list)
    priority: list[int] = field(default_factory=list)
    lc_offset: list[float] = field(default_factory=list)  # lane change: lateral start offset
    lc_start: list[float] = field(default_factory=list)
    lc_length: list[float] = field(default_factory=list)
    lc_origin: list[int] = field(default_factory=list)

    def add(self, kind: int, path: int, s: float, v: float, length: float, width: float, *,
            v_des: float = 0.0, d: float = 0.0, idm: bool = False, parked: bool = False,
            max_accel: float = 1.0, headway: float = 1.5, priority: int = PRIO_VEHICLE) -> int:
        self.kind.append(kind)
        self.path.append(path)
        self.s.append(s)
        self.v.append(v)
        self.v_des.append(v_des)
        self.length.append(length)
        self.width.append(width)
        self.d.append(d)
        self.idm.append(idm)
        self.parked.append(parked)
        self.max_accel.append(max_accel)
        self.headway.append(headway)
        self.priority.append(priority)
        self.lc_offset.append(0.0)
        self.lc_start.append(0.0)
        self.lc_length.append(1.0)
        self.lc_origin.append(-1)
        return len(self.kind) - 1

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.__dict__.items()}


@dataclass
class Scenario:
    """A populated world, ready to simulate."""

    world: World
    paths: PathSet
    bodies: Bodies
    ego_lanes: tuple[int, ...]
    crossers: list[list[tuple[int, bool]]]  # per crossing: (body, walks start->end)
    crossing_length: list[float]


# ---- placing ----------------------------------------------------------------------------------
class Placer:
    """Places bodies on a world; holds the random generator and the per-lane occupancy."""

    def __init__(self, world: World, cfg: SyntheticConfig, rng: np.random.Generator) -> None:
        self.w, self.cfg, self.rng = world, cfg, rng
        self.paths = PathSet(world.lanes, world.lane_length, extension=300.0)
        self.bodies = Bodies()
        self.on_lane: dict[int, list[tuple[float, float, int]]] = {}  # lane -> (s, half length, body)
        self.sim_s = (cfg.warmup_steps + cfg.history) * cfg.dt
        self.t0 = (cfg.warmup_steps + cfg.history - 1) * cfg.dt
        turn_w = cfg.intersection.turn_weights
        self.turn_weight = {TURN_STRAIGHT: turn_w[0], TURN_LEFT: turn_w[1], TURN_RIGHT: turn_w[2]}

    # -- paths --
    def choose_lanes(self, lane: int, need: float) -> tuple[int, ...]:
        """``lane`` and randomly chosen successors (turns weighted) until ``need`` m are covered."""
        lanes, total = [lane], float(self.w.lane_length[lane])
        while total < need:
            succ = self.w.successors[lanes[-1]]
            if not succ:
                break
            if len(succ) == 1:
                nxt = succ[0]
            else:
                nxt = succ[pick(self.rng, [self.turn_weight.get(self.w.lane_turn[j], 1.0) for j in succ])]
            lanes.append(nxt)
            total += float(self.w.lane_length[nxt])
        return tuple(lanes)

    def vehicle_class(self) -> tuple[float, float, float]:
        """(length, width, max acceleration) of a random vehicle class."""
        classes = self.cfg.vehicles.classes
        c = classes[pick(self.rng, [c.weight for c in classes])]
        return float(c.length.sample(self.rng)), float(c.width.sample(self.rng)), float(c.max_accel.sample(self.rng))

    # -- lane occupancy --
    def lane_free(self, lane: int, s: float, half: float, gap: float) -> bool:
        return all(abs(s - s2) >= half + h2 + gap for s2, h2, _ in self.on_lane.get(lane, []))

    def occupy(self, lane: int, s: float, half: float, body: int) -> None:
        self.on_lane.setdefault(lane, []).append((s, half, body))

    def add_vehicle(self, lanes: tuple[int, ...], s: float, *, priority: int = PRIO_VEHICLE,
                    parked: bool = False, d: float = 0.0, speed_factor: float | None = None) -> int:
        """A vehicle of a random class at arc length ``s`` on the path along ``lanes``."""
        vc, rng = self.cfg.vehicles, self.rng
        length, width, amax = self.vehicle_class()
        limit = self.w.lane_speed_limit[lanes[0]]
        f = vc.speed_factor.sample(rng) if speed_factor is None else speed_factor
        if not parked and rng.random() < vc.slow_prob:
            f *= vc.slow_factor.sample(rng)
        v_des = 0.0 if parked else float(limit * f)
        return self.bodies.add(VEHICLE, self.paths.lane_path(lanes), s, v_des, length, width, v_des=v_des,
                               d=d, idm=True, parked=parked, max_accel=amax,
                               headway=float(self.cfg.idm.time_headway.sample(rng)), priority=priority)

    def path_point(self, lanes: tuple[int, ...], s: float) -> tuple[int, float]:
        """(index into ``lanes``, local arc length) of arc length ``s`` along the lane sequence."""
        starts = np.concatenate([[0.0], np.cumsum(self.w.lane_length[list(lanes)])])
        k = int(np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(lanes) - 1))
        return k, float(s - starts[k])


def populate(world: World, cfg: SyntheticConfig, rng: np.random.Generator) -> Scenario:
    """Place the ego and all other bodies on ``world`` at the start of the warm-up."""
    pl = Placer(world, cfg, rng)
    ego_lanes, ego_s = _place_ego(pl)
    _place_ego_neighbours(pl, ego_lanes, ego_s)
    _place_double_parked(pl, ego_lanes, ego_s)
    _spawn_traffic(pl)
    _lane_changes(pl)
    _place_cyclists(pl)
    _place_kerbside(pl)
    crossers, lengths = _place_pedestrians(pl)
    return Scenario(world, pl.paths, pl.bodies, ego_lanes, crossers, lengths)


def _ego_need(pl: Placer, v: float) -> float:
    """Path length the ego needs beyond its start: the warm-up and history, then the route."""
    e, T = pl.cfg.ego, pl.cfg.horizon * pl.cfg.dt
    return v * (pl.sim_s + T) + 0.5 * e.route_accel * T * T + e.route_margin


def _place_ego(pl: Placer) -> tuple[tuple[int, ...], float]:
    w, cfg, rng = pl.w, pl.cfg, pl.rng
    lane, lo, hi = w.ego_starts[int(rng.integers(len(w.ego_starts)))]
    limit = w.lane_speed_limit[lane]
    v_des = float(limit * cfg.ego.speed_factor.sample(rng))
    need = _ego_need(pl, v_des)
    lanes = pl.choose_lanes(lane, hi + need)
    total = float(w.lane_length[list(lanes)].sum())
    hi_eff = min(hi, total - need, float(w.lane_length[lane]) - 1.0)
    s = float(rng.uniform(min(lo, hi_eff), hi_eff)) if hi_eff > 0 else 0.0
    s = max(s, 0.0)
    # Signal timing: the ego's first light starts red with the configured probability.
    plan = w.signals
    if plan.num_groups:
        groups = [w.lane_signal[i] for i in lanes if w.lane_signal[i] >= 0]
        g = groups[0] if groups else int(rng.integers(plan.num_groups))
        plan.choose_offset(g, bool(rng.random() < cfg.signals.red_start_prob), rng)
    e = cfg.ego
    ego = pl.bodies.add(VEHICLE, pl.paths.lane_path(lanes), s, v_des, e.length, e.width, v_des=v_des,
                        idm=True, max_accel=float(cfg.vehicles.classes[0].max_accel.sample(rng)),
                        headway=float(cfg.idm.time_headway.sample(rng)), priority=PRIO_EGO)
    pl.occupy(lane, s, e.length / 2, ego)
    return lanes, s


def _place_ego_neighbours(pl: Placer, lanes: tuple[int, ...], s_ego: float) -> None:
    """A leader ahead of and a follower behind the ego in its lane (each with a probability)."""
    e, rng, half_e = pl.cfg.ego, pl.rng, pl.cfg.ego.length / 2
    if rng.random() < e.leader_prob:
        b = pl.add_vehicle(lanes, 0.0, priority=PRIO_KEY)
        half = pl.bodies.length[b] / 2
        s = s_ego + half_e + e.leader_gap.sample(rng) + half
        k, local = pl.path_point(lanes, s)
        sub = lanes[k:]
        pl.bodies.path[b], pl.bodies.s[b] = pl.paths.lane_path(sub), local
        pl.occupy(sub[0], local, half, b)
    if rng.random() < e.follower_prob:
        b = pl.add_vehicle(lanes, 0.0, priority=PRIO_KEY)
        half = pl.bodies.length[b] / 2
        s = s_ego - half_e - e.follower_gap.sample(rng) - half
        if s > half:
            pl.bodies.s[b] = s
            pl.occupy(lanes[0], s, half, b)
        else:
            _drop_last(pl.bodies)


def _place_double_parked(pl: Placer, ego_lanes: tuple[int, ...], s_ego: float) -> None:
    """A vehicle stopped in a travel lane: in the ego's lane ahead, or on a random lane."""
    vc, rng = pl.cfg.vehicles, pl.rng
    if rng.random() >= vc.double_parked_prob:
        return
    d = -float(rng.uniform(0.0, 0.4))
    if rng.random() < vc.double_parked_ego_lane_prob:
        k, local = pl.path_point(ego_lanes, s_ego + vc.double_parked_ahead.sample(rng))
        lanes = (ego_lanes[k],)
    else:
        lane = pl.w.spawn_lanes[int(rng.integers(len(pl.w.spawn_lanes)))]
        lanes, local = (lane,), float(rng.uniform(0.2, 0.8) * pl.w.lane_length[lane])
    if pl.w.lane_is_connector[lanes[0]] or local > pl.w.lane_length[lanes[0]] - 8.0:
        return
    b = pl.add_vehicle(lanes, local, priority=PRIO_KEY, parked=True, d=d)
    half = pl.bodies.length[b] / 2
    if pl.lane_free(lanes[0], local, half, 1.0):
        pl.occupy(lanes[0], local, half, b)
    else:
        _drop_last(pl.bodies)


def _drop_last(b: Bodies) -> None:
    for lst in b.__dict__.values():
        lst.pop()


def _spawn_traffic(pl: Placer) -> None:
    """Vehicles on every spawn lane at a scene-wide density, with random gaps."""
    w, cfg, rng = pl.w, pl.cfg, pl.rng
    density = cfg.vehicles.density_per_100m.sample(rng)
    for lane in w.spawn_lanes:
        length = float(w.lane_length[lane])
        n = int(rng.poisson(density * length / 100.0))
        if n == 0:
            continue
        for s in np.sort(rng.uniform(0.0, length - 3.0, n))[::-1]:
            gap = cfg.vehicles.spawn_gap.sample(rng)
            need = float(s) + cfg.vehicles.path_extra + 30.0 * pl.sim_s
            lanes = pl.choose_lanes(lane, need)
            b = pl.add_vehicle(lanes, float(s))
            half = pl.bodies.length[b] / 2
            if pl.lane_free(lane, float(s), half, gap):
                pl.occupy(lane, float(s), half, b)
            else:
                _drop_last(pl.bodies)


def _lane_changes(pl: Placer) -> None:
    """Some moving vehicles start a smooth change to a neighbouring lane during the warm-up."""
    w, vc, rng, b = pl.w, pl.cfg.vehicles, pl.rng, pl.bodies
    for i in range(1, len(b.kind)):
        if b.parked[i] or b.priority[i] != PRIO_VEHICLE or rng.random() >= vc.lane_change_prob:
            continue
        lanes = pl.paths.lane_seq[b.path[i]]
        origin = lanes[0]
        options = [x for x in (w.lane_left[origin], w.lane_right[origin]) if x >= 0]
        if not options or b.v_des[i] < 3.0:
            continue
        target = options[int(rng.integers(len(options)))]
        start = b.s[i] + vc.lane_change_start.sample(rng)
        dist = max(b.v_des[i] * vc.lane_change_duration_s.sample(rng), 15.0)
        if start + dist > w.lane_length[origin] or not pl.lane_free(target, b.s[i], 10.0, 10.0):
            continue
        new = pl.choose_lanes(target, b.s[i] + vc.path_extra + 30.0 * pl.sim_s)
        b.path[i] = pl.paths.lane_path(new)
        b.lc_offset[i] = w.lane_width[origin] * (1.0 if target == w.lane_right[origin] else -1.0)
        b.lc_start[i], b.lc_length[i], b.lc_origin[i] = start, dist, origin
        pl.occupy(target, b.s[i], b.length[i] / 2, i)


def _place_cyclists(pl: Placer) -> None:
    """Cyclists riding near the right edge of kerb lanes (urban scenes)."""
    w, c, rng = pl.w, pl.cfg.cyclists, pl.rng
    if not w.curb_lanes or rng.random() >= c.prob:
        return
    for _ in range(c.count.sample_int(rng)):
        lane = w.curb_lanes[int(rng.integers(len(w.curb_lanes)))]
        length, width = float(c.length.sample(rng)), float(c.width.sample(rng))
        s = float(rng.uniform(0.0, max(w.lane_length[lane] - 10.0, 1.0)))
        if not pl.lane_free(lane, s, length / 2, 3.0):
            continue
        lanes = pl.choose_lanes(lane, s + 20.0 * pl.sim_s + 50.0)
        v = float(c.speed.sample(rng))
        d = -(w.lane_width[lane] / 2 - c.edge_clearance - width / 2)
        b = pl.bodies.add(CYCLIST, pl.paths.lane_path(lanes), s, v, length, width, v_des=v, d=d, idm=True,
                          max_accel=1.0, headway=1.0, priority=PRIO_SMALL)
        pl.occupy(lane, s, length / 2, b)


def _place_kerbside(pl: Placer) -> None:
    """Kerb-parked vehicles (just outside the rightmost lane) and static objects reaching into it."""
    w, cfg, rng = pl.w, pl.cfg, pl.rng
    avoid = _crossing_lane_positions(pl)
    rate = cfg.vehicles.curb_parked_per_100m.sample(rng)
    for lane in w.curb_lanes:
        L = float(w.lane_length[lane])
        half_lane = w.lane_width[lane] / 2
        taken: list[tuple[float, float]] = []
        for s in np.sort(rng.uniform(5.0, max(L - 20.0, 5.0), int(rng.poisson(rate * L / 100.0)))):
            length, width, _ = pl.vehicle_class()
            if length > 6.0 or any(abs(s - a) < length / 2 + h + 1.0 for a, h in taken) or \
                    any(abs(s - a) < 10.0 for a in avoid.get(lane, [])):
                continue
            taken.append((float(s), length / 2))
            pl.bodies.add(VEHICLE, pl.paths.lane_path((lane,)), float(s), 0.0, length, width,
                          d=-(half_lane + cfg.vehicles.curb_gap + width / 2), parked=True, priority=PRIO_SMALL)
    st = cfg.static
    if not w.curb_lanes or rng.random() >= st.prob:
        return
    lane = w.curb_lanes[int(rng.integers(len(w.curb_lanes)))]
    s = float(rng.uniform(10.0, max(w.lane_length[lane] - 20.0, 10.0)))
    for k in range(st.count.sample_int(rng)):
        size = float(st.size.sample(rng))
        d = -(w.lane_width[lane] / 2 + size / 2 - st.lane_intrusion.sample(rng))
        pl.bodies.add(STATIC, pl.paths.lane_path((lane,)), s + 2.5 * k, 0.0, size, size, d=d, parked=True,
                      priority=PRIO_STATIC)


def _crossing_lane_positions(pl: Placer) -> dict[int, list[float]]:
    out: dict[int, list[float]] = {}
    for c in pl.w.crossings:
        for lane, s, _ in crossing_hits(pl.w, c):
            out.setdefault(lane, []).append(s)
    return out


def _place_pedestrians(pl: Placer) -> tuple[list[list[tuple[int, bool]]], list[float]]:
    """Pedestrians walking or standing on sidewalks, crossing at crosswalks, waiting at the
    kerb, and jaywalking across the road."""
    w, p, rng = pl.w, pl.cfg.pedestrians, pl.rng
    sw_rate = p.sidewalk_per_100m.sample(rng)
    for poly in w.sidewalks:
        seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
        L = float(seg.sum())
        for _ in range(int(rng.poisson(sw_rate * L / 100.0))):
            forward = rng.random() < 0.5
            path = pl.paths.free_path(poly if forward else poly[::-1].copy())
            v = 0.0 if rng.random() < p.standing_prob else float(p.speed.sample(rng))
            s = float(rng.uniform(0.0, L)) - v * pl.t0
            pl.bodies.add(PEDESTRIAN, path, s, v, float(p.length.sample(rng)), float(p.width.sample(rng)),
                          priority=PRIO_PED)
    red_at_t0 = True
    if w.signal_crossing >= 0:
        red_at_t0 = w.signals.states(np.array([pl.t0]))[w.signal_crossing, 0] != LIGHT_GREEN
    crossers: list[list[tuple[int, bool]]] = []
    lengths: list[float] = []
    for c in w.crossings:
        L = float(np.linalg.norm(c.end - c.start))
        lengths.append(L)
        members: list[tuple[int, bool]] = []
        n = 0
        if not c.is_crosswalk:
            n = 1
        elif rng.random() < p.crossing_prob and (red_at_t0 or w.signal_crossing < 0):
            n = p.crossing_count.sample_int(rng)
        for _ in range(n):
            forward = rng.random() < 0.5
            v = float(p.speed.sample(rng))
            u0 = float(p.crossing_progress.sample(rng)) * L
            line = np.stack([c.start, c.end]) if forward else np.stack([c.end, c.start])
            b = pl.bodies.add(PEDESTRIAN, pl.paths.free_path(line), u0 - v * pl.t0, v,
                              float(p.length.sample(rng)), float(p.width.sample(rng)),
                              d=float(rng.uniform(-0.6, 0.6) * c.half_width), priority=PRIO_PED)
            members.append((b, forward))
        if c.is_crosswalk and rng.random() < p.waiting_prob:
            forward = rng.random() < 0.5
            line = np.stack([c.start, c.end]) if forward else np.stack([c.end, c.start])
            u = float(rng.uniform(0.0, 0.5))
            pl.bodies.add(PEDESTRIAN, pl.paths.free_path(line), u, 0.0, float(p.length.sample(rng)),
                          float(p.width.sample(rng)), d=float(rng.uniform(-0.5, 0.5) * c.half_width),
                          priority=PRIO_PED)
        crossers.append(members)
    return crossers, lengths


def crossing_hits(w: World, c: Crossing) -> list[tuple[int, float, float]]:
    """Where lane centerlines cross the crossing line: (lane, local arc length, distance along
    the crossing from its start), at most one hit per lane."""
    a, b = w.lane_xy[:-1], w.lane_xy[1:]
    p, r = c.start, c.end - c.start
    q = b - a
    denom = q[:, 0] * r[1] - q[:, 1] * r[0]
    ap = p - a
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ap[:, 0] * r[1] - ap[:, 1] * r[0]) / denom  # along the lane segment
        u = (ap[:, 0] * q[:, 1] - ap[:, 1] * q[:, 0]) / denom  # along the crossing
    seg_lane = np.searchsorted(w.lane_offsets, np.arange(len(a)), side="right") - 1
    same_lane = np.searchsorted(w.lane_offsets, np.arange(1, len(a) + 1), side="right") - 1 == seg_lane
    hit = same_lane & (np.abs(denom) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    out: list[tuple[int, float, float]] = []
    seen: set[int] = set()
    L = float(np.linalg.norm(r))
    for i in np.flatnonzero(hit):
        lane = int(seg_lane[i])
        if lane in seen:
            continue
        seen.add(lane)
        k = i - w.lane_offsets[lane]
        s_local = float(w.lane_cum[lane][k] + t[i] * np.linalg.norm(q[i]))
        out.append((lane, s_local, float(u[i] * L)))
    return out


# ---- simulating -------------------------------------------------------------------------------
@dataclass
class SimResult:
    """States of every body over the history window, and what the scene needs besides."""

    states: np.ndarray  # [N, H, 7]
    kind: np.ndarray  # [N]
    priority: np.ndarray  # [N]
    ego_s_t0: float
    times: np.ndarray  # simulation time of each history step


def _event_table(sc: Scenario, cfg: SyntheticConfig, times: np.ndarray, t_pad: np.ndarray) -> tuple[np.ndarray, dict]:
    """State table ``[R, T]`` (light groups, then lane-crossing rows, then an always-free row)
    and per-lane event lists ``lane -> [(local s, row)]``."""
    w, p = sc.world, cfg.pedestrians
    G = w.signals.num_groups
    rows = [w.signals.states(times)] if G else []
    events: dict[int, list[tuple[float, int]]] = {}
    for lane in range(w.num_lanes):
        if w.lane_signal[lane] >= 0:
            events.setdefault(lane, []).append((float(w.lane_length[lane]) - cfg.idm.stop_buffer, w.lane_signal[lane]))
    r = G
    b = sc.bodies
    for c, members, L in zip(w.crossings, sc.crossers, sc.crossing_length):
        moving = [(i, f) for i, f in members if b.v[i] > 0]
        if not moving:
            continue
        idx = np.array([i for i, _ in moving])
        fwd = np.array([f for _, f in moving])
        v = np.asarray(b.v)[idx]
        s = np.asarray(b.s)[idx][:, None] + v[:, None] * t_pad[None, :]
        u = np.where(fwd[:, None], s, L - s)
        sign = np.where(fwd, 1.0, -1.0)[:, None]
        for lane, s_hit, u_hit in crossing_hits(w, c):
            reach = w.lane_width[lane] / 2 + p.yield_lateral
            ahead = (u_hit - u) * sign  # distance still to walk until the lane's centerline
            occ = ((ahead > -reach) & (ahead < reach + v[:, None] * p.yield_lookahead_s)).any(axis=0)
            rows.append(np.where(occ, BLOCKED, 0).astype(np.int8)[None, :])
            events.setdefault(lane, []).append((s_hit - c.half_width - cfg.idm.stop_buffer, r))
            r += 1
    rows.append(np.zeros((1, len(times)), np.int8))
    return np.concatenate(rows, axis=0), events


def simulate(sc: Scenario, cfg: SyntheticConfig) -> SimResult:
    """Run the warm-up and history; return the history states of every body."""
    w, b = sc.world, sc.bodies.arrays()
    dt, H, W = cfg.dt, cfg.history, cfg.warmup_steps
    steps = W + H  # states at steps 0..steps; t0 = steps - 1, one step after t0 for velocities
    times = np.arange(steps + 1) * dt
    table, lane_events = _event_table(sc, cfg, times, times)
    free_row = table.shape[0] - 1
    N = len(b["kind"])
    s_all = b["s"][:, None] + b["v"][:, None] * times[None, :]  # constant-speed bodies
    idm = np.flatnonzero(b["idm"])
    if len(idm):
        bodies = _idm_bodies(sc, b, idm, lane_events, free_row)
        sim = IDMSimulation(bodies, w.num_lanes, _curve_speeds(w, cfg), cfg.idm, dt)
        sim.b.v = _initial_speeds(sim, table[:, 0], cfg)
        S, _ = sim.run(table, steps)
        s_all[idm] = S
    window = slice(W - 1, steps + 1)  # one step before the history to one after t0
    s_win = s_all[:, window]
    packed = sc.paths.pack()
    path = b["path"]
    x, y, h = packed.pose(path, s_win)
    d, dd = _lateral_offsets(b, s_win)
    nx, ny = -np.sin(h), np.cos(h)
    x, y = x + d * nx, y + d * ny
    heading = h + np.arctan(dd)
    vx = (x[:, 2:] - x[:, :-2]) / (2 * dt)
    vy = (y[:, 2:] - y[:, :-2]) / (2 * dt)
    states = np.empty((N, H, 7))
    states[..., 0], states[..., 1] = x[:, 1:-1], y[:, 1:-1]
    states[..., 2] = np.mod(heading[:, 1:-1] + np.pi, 2 * np.pi) - np.pi
    states[..., 3], states[..., 4] = vx, vy
    states[..., 5] = b["length"][:, None]
    states[..., 6] = b["width"][:, None]
    return SimResult(states, b["kind"], b["priority"], float(s_all[0, steps - 1]), times[W:steps])


def _lateral_offsets(b: dict[str, np.ndarray], s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lateral offset from the path and its derivative d(offset)/ds (smooth lane changes)."""
    d = np.repeat(b["d"][:, None], s.shape[1], axis=1)
    dd = np.zeros_like(d)
    lc = np.flatnonzero(b["lc_origin"] >= 0)
    if len(lc):
        L = b["lc_length"][lc][:, None]
        x = np.clip((s[lc] - b["lc_start"][lc][:, None]) / L, 0.0, 1.0)
        off = b["lc_offset"][lc][:, None]
        d[lc] += off * (1.0 - (3 * x**2 - 2 * x**3))
        dd[lc] = -off * 6 * x * (1 - x) / L
    return d, dd


def _idm_bodies(sc: Scenario, b: dict[str, np.ndarray], idm: np.ndarray,
                lane_events: dict[int, list[tuple[float, int]]], free_row: int) -> IDMBodies:
    """Pack the IDM bodies' parameters, lane tables and stop events into arrays."""
    paths = sc.paths
    seqs = [paths.lane_seq[p] for p in b["path"][idm]]
    K = max(len(q) for q in seqs)
    M = len(idm)
    lanes = np.full((M, K), -1, np.int64)
    start = np.full((M, K + 1), np.inf)
    ev_cache: dict[int, list[tuple[float, int]]] = {}
    evs = []
    for m, (p, q) in enumerate(zip(b["path"][idm], seqs)):
        lanes[m, :len(q)] = q
        st = paths.lane_start[p]
        start[m, :len(q)] = st
        if p not in ev_cache:
            ev_cache[p] = [(st[k] + s, row) for k, ln in enumerate(q) for s, row in lane_events.get(ln, [])]
        evs.append(ev_cache[p])
    E = max(1, max(len(e) for e in evs))
    ev_s = np.full((M, E), np.inf)
    ev_row = np.full((M, E), free_row, np.int64)
    for m, e in enumerate(evs):
        for k, (s, row) in enumerate(e):
            ev_s[m, k], ev_row[m, k] = s, row
    origin = b["lc_origin"][idm]
    first_len = sc.world.lane_length[lanes[:, 0]]
    until = np.minimum(b["lc_start"][idm] + 0.5 * b["lc_length"][idm], first_len)
    return IDMBodies(s=b["s"][idm].astype(float), v=b["v"][idm].astype(float), v_des=b["v_des"][idm].astype(float),
                     max_accel=b["max_accel"][idm].astype(float), headway=b["headway"][idm].astype(float),
                     half_length=b["length"][idm] / 2.0, parked=b["parked"][idm].astype(bool), lanes=lanes,
                     lane_start=start, lane2=origin.astype(np.int64), lane2_until=until,
                     event_s=ev_s, event_row=ev_row)


def _curve_speeds(w: World, cfg: SyntheticConfig) -> np.ndarray:
    """``[L]`` comfortable speed through each connector (inf elsewhere)."""
    k = w.connector_curvature()
    with np.errstate(divide="ignore"):
        return np.where(k > 1e-4, np.sqrt(cfg.idm.curve_lateral_acc / np.maximum(k, 1e-9)), np.inf)


def _initial_speeds(sim: IDMSimulation, states0: np.ndarray, cfg: SyntheticConfig, iterations: int = 6) -> np.ndarray:
    """Speeds at the start of the warm-up: the desired speed, reduced so that each body can
    stop comfortably behind its leader and before a red light (a few passes front to back)."""
    b, c = sim.b, cfg.idm
    s = b.s
    k = np.sum(s[:, None] >= b.lane_start, axis=1) - 1
    lane = b.lanes[sim.rows, k]
    st = states0[b.event_row]
    egap = b.event_s - (s + b.half_length)[:, None]
    blocked = (egap > 0) & (st != LIGHT_GREEN) & (st != 0)
    gap_e = np.where(blocked, egap, np.inf).min(axis=1)
    v = np.where(b.parked, 0.0, b.v_des)
    v = np.minimum(v, np.sqrt(2 * c.comfort_decel * np.maximum(gap_e - c.min_gap, 0.0)))
    dist_next = np.maximum(b.lane_start[sim.rows, k + 1] - s, 0.0)
    v = np.minimum(v, np.minimum(sim.curve_speed[sim.rows, k],
                                 np.sqrt(sim.curve_speed[sim.rows, k + 1] ** 2 + 2 * c.comfort_decel * dist_next)))
    for _ in range(iterations):
        v = np.minimum(v, sim.safe_speeds(s, v, k, lane))
    return np.where(b.parked, 0.0, v)
