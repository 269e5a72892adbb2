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
from typing import Any

import numpy as np

from sparq.scene.geometry import PolylineIndex
from sparq.scene.model import CYCLIST, LIGHT_GREEN, PEDESTRIAN, STATIC, VEHICLE
from sparq.scenes.synthetic.config import SyntheticConfig
from sparq.scenes.synthetic.idm import BLOCKED, IDMBodies, IDMSimulation
from sparq.scenes.synthetic.maps import TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT, World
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

    def __len__(self) -> int:
        return len(self.kind)

    def add(self, kind: int, path: Any, s: Any, v: Any, length: Any, width: Any, *, v_des: Any = 0.0,
            d: Any = 0.0, idm: bool = False, parked: bool = False, max_accel: Any = 1.0,
            headway: Any = 1.5, priority: int = PRIO_VEHICLE) -> int:
        """Append one body (scalars) or a block of bodies (arrays, scalars broadcast); returns
        the index of the first."""
        first = len(self.kind)
        values = dict(kind=kind, path=path, s=s, v=v, v_des=v_des, length=length, width=width, d=d,
                      idm=idm, parked=parked, max_accel=max_accel, headway=headway, priority=priority,
                      lc_offset=0.0, lc_start=0.0, lc_length=1.0, lc_origin=-1)
        sizes = [len(x) for x in values.values() if isinstance(x, np.ndarray)]
        n = max(sizes) if sizes else 1
        if sizes and (min(sizes) != n or n == 0):
            if n == 0 or min(sizes) == 0:
                return first  # an empty block adds nothing
            raise ValueError(f"Bodies.add: arrays of different lengths {sorted(set(sizes))}")
        for name, x in values.items():
            getattr(self, name).extend(x.tolist() if isinstance(x, np.ndarray) else [x] * n)
        return first

    def drop_last(self) -> None:
        for lst in self.__dict__.values():
            lst.pop()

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
    """Places bodies on a world; holds the random generator, the per-lane occupancy and the
    disc around the ego inside which bodies are placed."""

    def __init__(self, world: World, cfg: SyntheticConfig, rng: np.random.Generator) -> None:
        self.w, self.cfg, self.rng = world, cfg, rng
        self.paths = PathSet(world.lane_xy, world.lane_offsets, world.lane_length, extension=cfg.path_extension)
        self.bodies = Bodies()
        self.on_lane: dict[int, list[tuple[float, float, int]]] = {}  # lane -> (s, half length, body)
        self.sim_s = float(cfg.step_lengths().sum())
        self.t0 = cfg.t0
        turn_w = cfg.intersection.turn_weights
        self.turn_weight = {TURN_STRAIGHT: turn_w.straight, TURN_LEFT: turn_w.left, TURN_RIGHT: turn_w.right}
        self._route_paths: dict[int, tuple[list[tuple[int, ...]], np.ndarray, np.ndarray]] = {}
        self._disc: tuple[np.ndarray, np.ndarray] | None = None
        self.center = np.zeros(2)
        self.radius = np.inf
        classes = list(cfg.vehicles.classes.values())
        self._class_cum = np.cumsum([c.weight for c in classes])
        self._class_arrays = {
            k: np.array([getattr(getattr(c, part), attr) for c in classes])
            for k, (part, attr) in {"lm": ("length", "mean"), "ls": ("length", "std"), "llo": ("length", "lo"),
                                    "lhi": ("length", "hi"), "wm": ("width", "mean"), "ws": ("width", "std"),
                                    "wlo": ("width", "lo"), "whi": ("width", "hi"), "alo": ("max_accel", "lo"),
                                    "ahi": ("max_accel", "hi")}.items()}

    # -- routes and paths --
    def pick_routes(self, lane: int, n: int) -> tuple[list[tuple[int, ...]], np.ndarray]:
        """``n`` random routes from ``lane`` (turns weighted): their lanes and path indices."""
        if lane not in self._route_paths:
            chains, probs = self.w.routes(lane, self.turn_weight)
            cum = np.cumsum(probs)
            self._route_paths[lane] = (chains, cum / cum[-1], np.array([self.paths.lane_path(c) for c in chains]))
        chains, cum, path_ids = self._route_paths[lane]
        if len(chains) == 1:
            return [chains[0]] * n, np.full(n, path_ids[0])
        idx = np.minimum(np.searchsorted(cum, self.rng.random(n)), len(chains) - 1)
        return [chains[r] for r in idx], path_ids[idx]

    def disc_ranges(self) -> tuple[np.ndarray, np.ndarray]:
        """Per lane, the arc-length range inside the placement disc (see World.lane_ranges_in_disc)."""
        if self._disc is None:
            self._disc = self.w.lane_ranges_in_disc(self.center, self.radius)
        return self._disc

    def vehicle_classes(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lengths, widths and largest accelerations of ``n`` vehicles of random classes."""
        rng, ca = self.rng, self._class_arrays
        c = np.minimum(np.searchsorted(self._class_cum, rng.random(n) * self._class_cum[-1], side="right"),
                       len(self._class_cum) - 1)
        z = rng.standard_normal((2, n))
        length = np.clip(ca["lm"][c] + ca["ls"][c] * z[0], ca["llo"][c], ca["lhi"][c])
        width = np.clip(ca["wm"][c] + ca["ws"][c] * z[1], ca["wlo"][c], ca["whi"][c])
        accel = ca["alo"][c] + (ca["ahi"][c] - ca["alo"][c]) * rng.random(n)
        return length, width, accel

    def desired_speeds(self, limit: np.ndarray) -> np.ndarray:
        """Desired speeds around ``limit``; a share of slow vehicles well below it."""
        vc, rng = self.cfg.vehicles, self.rng
        n = len(limit)
        f = vc.speed_factor.sample(rng, n)
        slow = rng.random(n) < vc.slow_prob
        return limit * f * np.where(slow, vc.slow_factor.sample(rng, n), 1.0)

    # -- lane occupancy --
    def lane_free(self, lane: int, s: float, half: float, gap: float) -> bool:
        return all(abs(s - s2) >= half + h2 + gap for s2, h2, _ in self.on_lane.get(lane, []))

    def occupy(self, lane: int, s: float, half: float, body: int) -> None:
        self.on_lane.setdefault(lane, []).append((s, half, body))

    def add_vehicle(self, lanes: tuple[int, ...], s: float, *, priority: int = PRIO_VEHICLE,
                    parked: bool = False, d: float = 0.0) -> int:
        """One vehicle of a random class at arc length ``s`` on the path along ``lanes``."""
        length, width, amax = self.vehicle_classes(1)
        v_des = 0.0 if parked else float(self.desired_speeds(np.array([self.w.lane_speed_limit[lanes[0]]]))[0])
        return self.bodies.add(VEHICLE, self.paths.lane_path(lanes), s, v_des, float(length[0]), float(width[0]),
                               v_des=v_des, d=d, idm=True, parked=parked, max_accel=float(amax[0]),
                               headway=float(self.cfg.idm.time_headway.sample(self.rng)), priority=priority)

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
    """The ego on a random start lane and route; also fixes the spawn disc and signal timing."""
    w, cfg, rng = pl.w, pl.cfg, pl.rng
    lane, lo, hi = w.ego_starts[int(rng.integers(len(w.ego_starts)))]
    limit = w.lane_speed_limit[lane]
    v_des = float(limit * cfg.ego.speed_factor.sample(rng))
    need = _ego_need(pl, v_des)
    (lanes,), (path,) = pl.pick_routes(lane, 1)
    total = float(w.lane_length[list(lanes)].sum())
    hi_eff = min(hi, total - need, float(w.lane_length[lane]) - 1.0)
    s = max(float(rng.uniform(min(lo, hi_eff), hi_eff)) if hi_eff > 0 else 0.0, 0.0)
    # Place bodies only around where the ego will be during the history.
    ahead = cfg.spawn_lookahead * v_des * pl.sim_s
    k, local = pl.path_point(lanes, s + ahead)
    pl.center = w.lanes[lanes[k]][min(int(local / cfg.lane_spacing), len(w.lanes[lanes[k]]) - 1)]
    pl.radius = cfg.agent_radius + ahead + cfg.spawn_margin
    # Signal timing: the ego's first light starts red with the configured probability.
    plan = w.signals
    if plan.num_groups:
        groups = [w.lane_signal[i] for i in lanes if w.lane_signal[i] >= 0]
        g = groups[0] if groups else int(rng.integers(plan.num_groups))
        plan.choose_offset(g, bool(rng.random() < cfg.signals.red_start_prob), rng)
    e = cfg.ego
    ego = pl.bodies.add(VEHICLE, path, s, v_des, e.length, e.width, v_des=v_des, idm=True,
                        max_accel=float(next(iter(cfg.vehicles.classes.values())).max_accel.sample(rng)),
                        headway=float(cfg.idm.time_headway.sample(rng)), priority=PRIO_EGO)
    pl.occupy(lane, s, e.length / 2, ego)
    return lanes, s


def _place_ego_neighbours(pl: Placer, lanes: tuple[int, ...], s_ego: float) -> None:
    """A leader ahead of and a follower behind the ego in its lane (each with a probability)."""
    e, rng, half_e = pl.cfg.ego, pl.rng, pl.cfg.ego.length / 2
    if rng.random() < e.leader_prob:
        b = pl.add_vehicle(lanes, 0.0, priority=PRIO_KEY)
        half = pl.bodies.length[b] / 2
        # Bumper gap: a time headway at the ego's desired speed, within leader_gap.
        gap = float(np.clip(pl.bodies.v_des[0] * e.leader_headway.sample(rng), e.leader_gap.lo, e.leader_gap.hi))
        k, local = pl.path_point(lanes, s_ego + half_e + gap + half)
        pl.bodies.path[b], pl.bodies.s[b] = pl.paths.lane_path(lanes[k:]), local
        pl.occupy(lanes[k], local, half, b)
    if rng.random() < e.follower_prob:
        b = pl.add_vehicle(lanes, 0.0, priority=PRIO_KEY)
        half = pl.bodies.length[b] / 2
        s = s_ego - half_e - e.follower_gap.sample(rng) - half
        if s > half:
            pl.bodies.s[b] = s
            pl.occupy(lanes[0], s, half, b)
        else:
            pl.bodies.drop_last()


def _place_double_parked(pl: Placer, ego_lanes: tuple[int, ...], s_ego: float) -> None:
    """A vehicle stopped in a travel lane: in the ego's lane ahead, or on a random lane."""
    vc, rng = pl.cfg.vehicles, pl.rng
    if rng.random() >= vc.double_parked_prob:
        return
    d = -float(vc.double_parked_lateral.sample(rng))
    if rng.random() < vc.double_parked_ego_lane_prob:
        k, local = pl.path_point(ego_lanes, s_ego + vc.double_parked_ahead.sample(rng))
        lanes = (ego_lanes[k],)
    else:
        lane = pl.w.spawn_lanes[int(rng.integers(len(pl.w.spawn_lanes)))]
        lanes, local = (lane,), float(vc.double_parked_position.sample(rng) * pl.w.lane_length[lane])
    if pl.w.lane_is_connector[lanes[0]] or local > pl.w.lane_length[lanes[0]] - vc.double_parked_end_clearance:
        return
    b = pl.add_vehicle(lanes, local, priority=PRIO_KEY, parked=True, d=d)
    half = pl.bodies.length[b] / 2
    if pl.lane_free(lanes[0], local, half, vc.double_parked_gap):
        pl.occupy(lanes[0], local, half, b)
    else:
        pl.bodies.drop_last()


def _spawn_traffic(pl: Placer) -> None:
    """Vehicles on every spawn lane inside the disc at a scene-wide density (Poisson counts,
    uniform positions); a vehicle too close to the one ahead of it, or to a body already
    placed, is left out."""
    w, cfg, rng = pl.w, pl.cfg, pl.rng
    lanes = np.asarray(w.spawn_lanes, np.int64)
    lo, hi = pl.disc_ranges()
    lo, hi = lo[lanes], np.minimum(hi[lanes], w.lane_length[lanes] - cfg.vehicles.spawn_end_margin)
    ok = np.isfinite(lo) & (hi > lo)
    lanes, lo, hi = lanes[ok], lo[ok], hi[ok]
    counts = rng.poisson(cfg.vehicles.density_per_100m.sample(rng) * (hi - lo) / 100.0)
    n = int(counts.sum())
    if n == 0:
        return
    lane = np.repeat(lanes, counts)
    s = np.repeat(lo, counts) + rng.random(n) * np.repeat(hi - lo, counts)
    order = np.lexsort((-s, lane))
    lane, s = lane[order], s[order]
    length, width, amax = pl.vehicle_classes(n)
    half = length / 2
    gap = cfg.vehicles.spawn_gap.sample(rng, n)
    same = np.concatenate([[False], lane[1:] == lane[:-1]])  # the previous one is ahead in the lane
    prev_s, prev_half = np.roll(s, 1), np.roll(half, 1)
    keep = ~same | (prev_s - s >= prev_half + half + gap)
    for ln, items in pl.on_lane.items():
        on = lane == ln
        for s2, h2, _ in items:
            keep &= ~on | (np.abs(s - s2) >= half + h2 + gap)
    lane, s, length, width, amax, half = lane[keep], s[keep], length[keep], width[keep], amax[keep], half[keep]
    n = len(lane)
    paths = np.empty(n, np.int64)
    for ln in np.unique(lane):
        sel = lane == ln
        paths[sel] = pl.pick_routes(int(ln), int(sel.sum()))[1]
    v_des = pl.desired_speeds(np.asarray(w.lane_speed_limit)[lane])
    first = pl.bodies.add(VEHICLE, paths, s, v_des, length, width, v_des=v_des, idm=True, max_accel=amax,
                          headway=cfg.idm.time_headway.sample(rng, n))
    for i in range(n):
        pl.occupy(int(lane[i]), float(s[i]), float(half[i]), first + i)


def _lane_changes(pl: Placer) -> None:
    """Some moving vehicles start a smooth change to a neighbouring lane during the warm-up."""
    w, vc, rng, b = pl.w, pl.cfg.vehicles, pl.rng, pl.bodies
    cand = np.flatnonzero(rng.random(len(b)) < vc.lane_change_prob)
    for i in cand:
        if i == 0 or b.parked[i] or b.priority[i] != PRIO_VEHICLE or b.v_des[i] < vc.lane_change_min_speed:
            continue
        origin = pl.paths.lane_seq[b.path[i]][0]
        options = [x for x in (w.lane_left[origin], w.lane_right[origin]) if x >= 0]
        if not options:
            continue
        target = options[int(rng.integers(len(options)))]
        start = b.s[i] + vc.lane_change_start.sample(rng)
        dist = max(b.v_des[i] * vc.lane_change_duration_s.sample(rng), vc.lane_change_min_distance)
        clear = vc.lane_change_clearance
        if start + dist > w.lane_length[origin] or not pl.lane_free(target, b.s[i], clear, clear):
            continue
        b.path[i] = int(pl.pick_routes(target, 1)[1][0])
        b.lc_offset[i] = w.lane_width[origin] * (1.0 if target == w.lane_right[origin] else -1.0)
        b.lc_start[i], b.lc_length[i], b.lc_origin[i] = start, dist, origin
        pl.occupy(target, b.s[i], b.length[i] / 2, int(i))


def _place_cyclists(pl: Placer) -> None:
    """Cyclists riding near the right edge of kerb lanes (urban scenes)."""
    w, c, rng = pl.w, pl.cfg.cyclists, pl.rng
    if not w.curb_lanes or rng.random() >= c.prob:
        return
    lo, hi = pl.disc_ranges()
    for _ in range(c.count.sample_int(rng)):
        lane = w.curb_lanes[int(rng.integers(len(w.curb_lanes)))]
        top = min(hi[lane], w.lane_length[lane] - c.end_clearance)
        if not np.isfinite(lo[lane]) or top <= lo[lane]:
            continue
        length, width = float(c.length.sample(rng)), float(c.width.sample(rng))
        s = float(rng.uniform(lo[lane], top))
        if not pl.lane_free(lane, s, length / 2, c.spawn_gap):
            continue
        path = int(pl.pick_routes(lane, 1)[1][0])
        v = float(c.speed.sample(rng))
        d = -(w.lane_width[lane] / 2 - c.edge_clearance - width / 2)
        b = pl.bodies.add(CYCLIST, path, s, v, length, width, v_des=v, d=d, idm=True, max_accel=c.max_accel,
                          headway=c.time_headway, priority=PRIO_SMALL)
        pl.occupy(lane, s, length / 2, b)


def _place_kerbside(pl: Placer) -> None:
    """Kerb-parked vehicles (just outside the rightmost lane) and static objects reaching into it."""
    w, cfg, rng = pl.w, pl.cfg, pl.rng
    vc = cfg.vehicles
    hits = [(lane, s) for ci in range(len(w.crossings)) for lane, s, _ in w.crossing_hits(ci)]
    rate = vc.curb_parked_per_100m.sample(rng)
    lo, hi = pl.disc_ranges()
    lanes = np.asarray(w.curb_lanes, np.int64)
    if len(lanes):
        a = np.maximum(lo[lanes], vc.kerb_clearance.lo)
        b = np.minimum(hi[lanes], w.lane_length[lanes] - vc.kerb_clearance.hi)
        ok = np.isfinite(a) & (b > a)
        lanes, a, b = lanes[ok], a[ok], b[ok]
        counts = rng.poisson(rate * (b - a) / 100.0)
        n = int(counts.sum())
    else:
        n = 0
    if n:
        lane = np.repeat(lanes, counts)
        s = np.repeat(a, counts) + rng.random(n) * np.repeat(b - a, counts)
        order = np.lexsort((s, lane))
        lane, s = lane[order], s[order]
        length, width, _ = pl.vehicle_classes(n)
        same = np.concatenate([[False], lane[1:] == lane[:-1]])
        spacing = np.concatenate([[np.inf], np.diff(s) - 0.5 * (length[1:] + length[:-1])])
        keep = (~same | (spacing >= vc.curb_parked_spacing)) & (length <= vc.curb_parked_max_length)
        if hits:
            hl, hs = np.array(hits).T
            near = (lane[:, None] == hl[None, :]) & (np.abs(s[:, None] - hs[None, :]) < vc.crossing_clearance)
            keep &= ~near.any(axis=1)
        lane, s, length, width = lane[keep], s[keep], length[keep], width[keep]
        if len(lane):
            paths = np.array([pl.paths.lane_path((int(x),)) for x in lane])
            d = -(np.asarray(w.lane_width)[lane] / 2 + vc.curb_gap + width / 2)
            pl.bodies.add(VEHICLE, paths, s, 0.0, length, width, d=d, parked=True, priority=PRIO_SMALL)
    st = cfg.static
    if not w.curb_lanes or rng.random() >= st.prob:
        return
    lane = w.curb_lanes[int(rng.integers(len(w.curb_lanes)))]
    a, b = max(lo[lane], st.clearance.lo), min(hi[lane], w.lane_length[lane] - st.clearance.hi)
    if not np.isfinite(a) or b <= a:
        return
    n = st.count.sample_int(rng)
    size = st.size.sample(rng, n)
    d = -(w.lane_width[lane] / 2 + size / 2 - st.lane_intrusion.sample(rng, n))
    pl.bodies.add(STATIC, pl.paths.lane_path((lane,)), rng.uniform(a, b) + st.spacing * np.arange(n), 0.0, size, size,
                  d=d, parked=True, priority=PRIO_STATIC)


def polyline_range_in_disc(poly: np.ndarray, center: np.ndarray, radius: float) -> tuple[float, float] | None:
    """Smallest and largest arc length of ``poly`` within ``radius`` of ``center`` (None if none)."""
    a, d = poly[:-1], np.diff(poly, axis=0)
    seg = np.linalg.norm(d, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    # |a + t d - c|^2 <= r^2  <=>  A t^2 + 2 B t + C <= 0
    f = a - center
    A = np.maximum(np.sum(d * d, axis=1), 1e-12)
    B = np.sum(f * d, axis=1)
    C = np.sum(f * f, axis=1) - radius * radius
    disc = B * B - A * C
    ok = disc >= 0
    if not ok.any():
        return None
    root = np.sqrt(np.maximum(disc, 0.0))
    t0 = np.clip((-B - root) / A, 0.0, 1.0)
    t1 = np.clip((-B + root) / A, 0.0, 1.0)
    ok &= t1 > t0
    if not ok.any():
        return None
    return float((cum[:-1] + t0 * seg)[ok].min()), float((cum[:-1] + t1 * seg)[ok].max())


def _place_pedestrians(pl: Placer) -> tuple[list[list[tuple[int, bool]]], list[float]]:
    """Pedestrians walking or standing on sidewalks, crossing at crosswalks, waiting at the
    kerb, and jaywalking across the road."""
    w, p, rng = pl.w, pl.cfg.pedestrians, pl.rng
    sw_rate = p.sidewalk_per_100m.sample(rng)
    for poly in w.sidewalks:
        span = polyline_range_in_disc(poly, pl.center, pl.radius)
        if span is None:
            continue
        L = float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())
        n = int(rng.poisson(sw_rate * (span[1] - span[0]) / 100.0))
        if n == 0:
            continue
        u = span[0] + rng.random(n) * (span[1] - span[0])  # position at t0 along the sidewalk
        forward = rng.random(n) < p.forward_prob
        v = np.where(rng.random(n) < p.standing_prob, 0.0, p.speed.sample(rng, n))
        fwd_path, rev_path = pl.paths.free_path(poly), pl.paths.free_path(poly[::-1].copy())
        s_t0 = np.where(forward, u, L - u)
        pl.bodies.add(PEDESTRIAN, np.where(forward, fwd_path, rev_path), s_t0 - v * pl.t0, v,
                      p.length.sample(rng, n), p.width.sample(rng, n), priority=PRIO_PED)
    red_at_t0 = True
    if w.signal_crossing >= 0:
        red_at_t0 = w.signals.states(np.array([pl.t0]))[w.signal_crossing, 0] != LIGHT_GREEN
    crossers: list[list[tuple[int, bool]]] = []
    lengths: list[float] = []
    for c in w.crossings:
        L = float(np.linalg.norm(c.end - c.start))
        lengths.append(L)
        members: list[tuple[int, bool]] = []
        crossers.append(members)
        mid = 0.5 * (c.start + c.end)
        if np.hypot(*(mid - pl.center)) > pl.radius:
            continue
        n = 0
        if not c.is_crosswalk:
            n = 1
        elif rng.random() < p.crossing_prob and (red_at_t0 or w.signal_crossing < 0):
            n = p.crossing_count.sample_int(rng)
        fwd_path = pl.paths.free_path(np.stack([c.start, c.end]))
        rev_path = pl.paths.free_path(np.stack([c.end, c.start]))
        for _ in range(n):
            forward = bool(rng.random() < p.forward_prob)
            v = float(p.speed.sample(rng))
            u0 = float(p.crossing_progress.sample(rng)) * L
            b = pl.bodies.add(PEDESTRIAN, fwd_path if forward else rev_path, u0 - v * pl.t0, v,
                              float(p.length.sample(rng)), float(p.width.sample(rng)),
                              d=float(rng.uniform(-1.0, 1.0) * p.crossing_lateral * c.half_width), priority=PRIO_PED)
            members.append((b, forward))
        if c.is_crosswalk and rng.random() < p.waiting_prob:
            forward = bool(rng.random() < p.forward_prob)
            pl.bodies.add(PEDESTRIAN, fwd_path if forward else rev_path, float(p.waiting_position.sample(rng)), 0.0,
                          float(p.length.sample(rng)), float(p.width.sample(rng)),
                          d=float(rng.uniform(-1.0, 1.0) * p.crossing_lateral * c.half_width), priority=PRIO_PED)
    return crossers, lengths


# ---- simulating -------------------------------------------------------------------------------
@dataclass
class SimResult:
    """States of every body over the history window, and what the scene needs besides."""

    states: np.ndarray  # [N, H, 7]
    kind: np.ndarray  # [N]
    priority: np.ndarray  # [N]
    ego_s_t0: float
    times: np.ndarray  # simulation time of each history step
    warmup: Any = field(default=None, repr=False, compare=False)  # the run, for LiveTraffic to go on from


def _event_table(sc: Scenario, cfg: SyntheticConfig, times: np.ndarray) -> tuple[np.ndarray, dict]:
    """State table ``[R, T]`` at simulation ``times`` (light groups, then one row per lane
    crossing a pedestrian crossing, BLOCKED while a crosser is on or about to step onto that
    lane, then an always-free row) and per-lane stop lists ``lane -> [(local s, row)]``."""
    w, p = sc.world, cfg.pedestrians
    G = w.signals.num_groups
    rows = [w.signals.states(times)] if G else []
    events: dict[int, list[tuple[float, int]]] = {}
    for lane in range(w.num_lanes):
        if w.lane_signal[lane] >= 0:
            events.setdefault(lane, []).append((float(w.lane_length[lane]) - cfg.idm.stop_buffer, w.lane_signal[lane]))
    r = G
    b = sc.bodies
    for ci, (c, members, L) in enumerate(zip(w.crossings, sc.crossers, sc.crossing_length)):
        moving = [(i, f) for i, f in members if b.v[i] > 0]
        if not moving:
            continue
        idx = np.array([i for i, _ in moving])
        fwd = np.array([f for _, f in moving])
        v = np.asarray(b.v)[idx]
        s = np.asarray(b.s)[idx][:, None] + v[:, None] * times[None, :]
        u = np.where(fwd[:, None], s, L - s)
        sign = np.where(fwd, 1.0, -1.0)[:, None]
        for lane, s_hit, u_hit in w.crossing_hits(ci):
            reach = w.lane_width[lane] / 2 + p.yield_lateral
            ahead = (u_hit - u) * sign  # distance still to walk until the lane's centerline
            occ = ((ahead > -reach) & (ahead < reach + v[:, None] * p.yield_lookahead_s)).any(axis=0)
            rows.append(np.where(occ, BLOCKED, 0).astype(np.int8)[None, :])
            events.setdefault(lane, []).append((s_hit - c.half_width - cfg.idm.stop_buffer, r))
            r += 1
    rows.append(np.zeros((1, len(times)), np.int8))
    return np.concatenate(rows, axis=0), events


@dataclass
class _Warmup:
    """The warm-up and history run of a scenario, kept for :class:`LiveTraffic`."""

    bodies: dict[str, np.ndarray]
    idm: np.ndarray  # rows of the IDM bodies among all bodies
    sim: IDMSimulation | None
    S: np.ndarray  # [M, steps + 1] arc lengths of the IDM bodies at the macro steps
    V: np.ndarray
    A: np.ndarray  # [M, steps + 1], zero-padded
    lane_events: dict


def _warmup(sc: Scenario, cfg: SyntheticConfig) -> tuple[_Warmup, np.ndarray]:
    b = sc.bodies.arrays()
    dts = cfg.step_lengths()
    times = np.concatenate([[0.0], np.cumsum(dts)])
    table, lane_events = _event_table(sc, cfg, times)
    free_row = table.shape[0] - 1
    idm = np.flatnonzero(b["idm"])
    sim, S, V, A = None, np.zeros((0, len(times))), np.zeros((0, len(times))), np.zeros((0, len(times)))
    if len(idm):
        bodies = _idm_bodies(sc, b, idm, lane_events, free_row)
        sim = IDMSimulation(bodies, sc.world.num_lanes, _curve_speeds(sc.world, cfg), cfg.idm, cfg.dt)
        bodies.v = _initial_speeds(sim, table[:, 0], cfg)
        S, V, A = sim.run(table, dts)
        A = np.pad(A, ((0, 0), (0, 1)))
    return _Warmup(b, idm, sim, S, V, A, lane_events), times


def _body_states(sc: Scenario, b: dict[str, np.ndarray], s: np.ndarray) -> tuple[np.ndarray, ...]:
    """x, y, heading ``[N, T]`` of every body at arc lengths ``s [N, T]`` (lateral offsets
    and lane changes included)."""
    x, y, h = sc.paths.pose(b["path"], s)
    d, dd = _lateral_offsets(b, s)
    x, y = x - d * np.sin(h), y + d * np.cos(h)
    return x, y, h + np.arctan(dd)


def simulate(sc: Scenario, cfg: SyntheticConfig) -> SimResult:
    """Run the warm-up and history; return the history states of every body."""
    dt, H = cfg.dt, cfg.history
    run, times = _warmup(sc, cfg)
    b, idm = run.bodies, run.idm
    N = len(b["kind"])
    # Fine states: one step before the history, the history, one step after t0.
    m, W = cfg.history_substeps, cfg.warmup_steps
    j = np.arange(H + 2)
    macro, tau = W + j // m, (j % m) * dt
    t_fine = times[macro] + tau
    s_win = b["s"][:, None] + b["v"][:, None] * t_fine[None, :]  # constant-speed bodies
    if len(idm):
        s_win[idm] = _within_steps(run.S[:, macro], run.V[:, macro], run.A[:, macro], tau)
    x, y, heading = _body_states(sc, b, s_win)
    vx = (x[:, 2:] - x[:, :-2]) / (2 * dt)
    vy = (y[:, 2:] - y[:, :-2]) / (2 * dt)
    states = np.empty((N, H, 7))
    states[..., 0], states[..., 1] = x[:, 1:-1], y[:, 1:-1]
    states[..., 2] = np.mod(heading[:, 1:-1] + np.pi, 2 * np.pi) - np.pi
    states[..., 3], states[..., 4] = vx, vy
    states[..., 5] = b["length"][:, None]
    states[..., 6] = b["width"][:, None]
    return SimResult(states, b["kind"], b["priority"], float(s_win[0, -2]), t_fine[1:-1], run)


class LiveTraffic:
    """The scenario's traffic driven on from t0, one ``dt`` at a time, with the ego driven from
    outside (closed loop).

    The warm-up is the one of :func:`simulate`; from t0 on, every IDM body takes IDM steps of
    ``dt``, the other bodies keep their constant speed. Before each step the caller sets where
    the ego is along its own path (:meth:`set_ego`): the IDM bodies whose paths share its lanes
    react to it as to any leader (a car behind the ego brakes when the ego brakes). An ego that
    has left its path sideways (a lane change, a swerve) by more than ``visible_lateral`` m is
    not a leader of anyone (IDM bodies follow paths, not free space).
    """

    def __init__(self, sc: Scenario, cfg: SyntheticConfig, num_steps: int, run: _Warmup | None = None) -> None:
        """``run``: the warm-up :func:`simulate` made of ``sc`` (``SimResult.warmup``), else run again."""
        self.sc, self.cfg, self.dt = sc, cfg, cfg.dt
        if run is None:
            run, _ = _warmup(sc, cfg)
        self.b, self.idm, self.sim = run.bodies, run.idm, run.sim
        H, m, W = cfg.history, cfg.history_substeps, cfg.warmup_steps
        # t0 is history index H - 1, which :func:`simulate` samples at fine index j = H (its
        # window starts one step before the history): the IDM bodies start from there
        macro, tau = W + H // m, (H % m) * cfg.dt
        self.t0 = cfg.t0
        self.time = self.t0
        self.step_index = 0
        self.times = self.t0 + np.arange(num_steps + 1) * cfg.dt
        table, _ = _event_table(sc, cfg, self.times)
        self.table = table
        self.state = None
        if self.sim is not None:
            s = _within_steps(run.S[:, macro], run.V[:, macro], run.A[:, macro], tau)
            t_stop = np.where(run.A[:, macro] < 0, run.V[:, macro] / np.maximum(-run.A[:, macro], 1e-12), np.inf)
            v = np.maximum(run.V[:, macro] + run.A[:, macro] * np.minimum(tau, t_stop), 0.0)
            self.state = self.sim.start(s, v)
        rows = np.flatnonzero(self.idm == 0)
        self.ego_row = int(rows[0]) if len(rows) else -1
        # The ego's path as a polyline, for projecting the ego onto it.
        ego_path = int(self.b["path"][0])
        self._ego_path = np.array([ego_path])
        grid = np.arange(-20.0, float(sc.paths.lane_start[ego_path][-1]) + 20.0, 0.5)
        px, py, _ = sc.paths.pose(self._ego_path, grid[None, :])
        self._ego_poly = PolylineIndex(np.stack([px[0], py[0]], axis=1))
        self._ego_grid0 = float(grid[0])

    def arc_lengths(self) -> np.ndarray:
        """``[N]`` arc length of every body along its path now."""
        b = self.b
        s = b["s"] + b["v"] * self.time
        if self.state is not None:
            s = s.copy()
            s[self.idm] = self.state.s
        return s

    def speeds(self) -> np.ndarray:
        b = self.b
        v = np.where(b["parked"], 0.0, b["v"]).astype(np.float64)
        if self.state is not None:
            v = v.copy()
            v[self.idm] = self.state.v
        return v

    def states(self, rows: np.ndarray | None = None) -> np.ndarray:
        """``[N, 7]`` the state of every body (or of ``rows``) now (the ego row is the traffic
        model's own ego, not the driven one); velocity along the heading of the pose."""
        s, v = self.arc_lengths(), self.speeds()
        if rows is not None:
            s, v = s[rows], v[rows]
        return self.states_at(s[:, None], v[:, None], rows)[:, 0]

    def states_at(self, s: np.ndarray, v: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """``[N, T, 7]`` states of the bodies (or of ``rows``) at arc lengths ``s [N, T]`` and
        speeds ``v [N, T]`` (several steps at once: :meth:`states` of each step, in one pass)."""
        b = self.b
        if rows is not None:
            b = {k: a[rows] for k, a in b.items()}
        x, y, h = _body_states(self.sc, b, s)
        out = np.empty(s.shape + (7,))
        out[..., 0], out[..., 1] = x, y
        out[..., 2] = np.mod(h + np.pi, 2 * np.pi) - np.pi
        out[..., 3], out[..., 4] = v * np.cos(h), v * np.sin(h)
        out[..., 5], out[..., 6] = b["length"][:, None], b["width"][:, None]
        return out

    def set_ego(self, xy: np.ndarray, speed: float, visible_lateral: float) -> None:
        """Tell the traffic where the driven ego is (scenario frame) before the next step."""
        if self.state is None or self.ego_row < 0:
            return
        proj = self._ego_poly.project(np.asarray(xy, np.float64)[None])
        if abs(float(proj.d[0])) <= visible_lateral:
            self.state.s[self.ego_row] = float(proj.s[0]) + self._ego_grid0
        else:  # far ahead of everyone: nobody follows it
            self.state.s[self.ego_row] = 1e7
        self.state.v[self.ego_row] = float(speed)

    def step(self) -> None:
        """Advance every body by ``dt``."""
        if self.step_index + 1 >= len(self.times):
            raise IndexError(f"LiveTraffic: only {len(self.times) - 1} steps were prepared")
        if self.state is not None:
            self.sim.step(self.state, self.table[:, self.step_index], self.dt)
        self.step_index += 1
        self.time = float(self.times[self.step_index])


def _within_steps(s: np.ndarray, v: np.ndarray, a: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Arc length ``tau`` after a step's start under its constant acceleration ``a`` (a body
    that comes to rest within the step stays where it stopped)."""
    t_stop = np.where(a < 0, v / np.maximum(-a, 1e-12), np.inf)
    t = np.minimum(tau, t_stop)
    return s + v * t + 0.5 * a * t * t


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
        st = paths.lane_start[p][:-1]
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
    k = np.asarray(w.lane_curvature)
    with np.errstate(divide="ignore"):
        return np.where(k > 1e-4, np.sqrt(cfg.idm.curve_lateral_acc / np.maximum(k, 1e-9)), np.inf)


def _initial_speeds(sim: IDMSimulation, states0: np.ndarray, cfg: SyntheticConfig) -> np.ndarray:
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
    for _ in range(c.initial_speed_passes):
        v = np.minimum(v, sim.safe_speeds(s, v, k, lane))
    return np.where(b.parked, 0.0, v)
