"""Map families of the synthetic world, built analytically with numpy.

Each family builder (:func:`build_straight`, :func:`build_curved`, :func:`build_intersection`,
:func:`build_merge`) returns a :class:`World`: the lanes, lines, crosswalks, areas and stop lines
that become the scene's :class:`~sparq.scene.model.MapData`, plus what the traffic simulation
needs (signal plan, where the ego may start, kerbs, sidewalks, pedestrian crossings).

Conventions: right-hand traffic; the local frame of a road is its reference line (arc length
``sigma``, lateral offset positive to the left). Lanes driving along the reference lie to its
right, opposite lanes to its left; lane ``k = 0`` is the innermost lane of its direction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sparq.scene.geometry import resample_polyline
from sparq.scene.model import LANE_BOUNDARY, LIGHT_GREEN, LIGHT_RED, LIGHT_YELLOW, NO_LANE, ROAD_EDGE
from sparq.scenes.synthetic.config import SyntheticConfig, pick

TURN_NONE, TURN_STRAIGHT, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3


# ---- reference lines -------------------------------------------------------------------------
class Reference:
    """A reference line made of constant-curvature pieces (lines and arcs), evaluated exactly.

    ``pieces`` is a list of ``(length, curvature)``; curvature > 0 turns left.
    """

    def __init__(self, start: np.ndarray, heading: float, pieces: list[tuple[float, float]]) -> None:
        self.lengths = np.array([p[0] for p in pieces], dtype=np.float64)
        self.curvature = np.array([p[1] for p in pieces], dtype=np.float64)
        self.starts = np.concatenate([[0.0], np.cumsum(self.lengths)[:-1]])
        self.length = float(self.lengths.sum())
        self.max_curvature = float(np.abs(self.curvature).max())
        n = len(pieces)
        self.x0, self.y0, self.h0 = np.zeros(n), np.zeros(n), np.zeros(n)
        x, y, h = float(start[0]), float(start[1]), float(heading)
        for i in range(n):
            self.x0[i], self.y0[i], self.h0[i] = x, y, h
            (x, y), h = self._advance(x, y, h, self.lengths[i], self.curvature[i])

    @staticmethod
    def _advance(x: float, y: float, h: float, ds: float, k: float) -> tuple[tuple[float, float], float]:
        if abs(k) < 1e-12:
            return (x + ds * np.cos(h), y + ds * np.sin(h)), h
        h1 = h + k * ds
        return (x + (np.sin(h1) - np.sin(h)) / k, y - (np.cos(h1) - np.cos(h)) / k), h1

    def evaluate(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points ``[N, 2]`` and headings ``[N]`` at arc lengths ``sigma``."""
        sigma = np.asarray(sigma, dtype=np.float64)
        if len(self.lengths) == 1 and self.curvature[0] == 0.0:  # a straight line
            c, s = np.cos(self.h0[0]), np.sin(self.h0[0])
            return np.stack([self.x0[0] + sigma * c, self.y0[0] + sigma * s], axis=1), np.full(len(sigma), self.h0[0])
        i = np.clip(np.searchsorted(self.starts, sigma, side="right") - 1, 0, len(self.starts) - 1)
        ds, k, h0 = sigma - self.starts[i], self.curvature[i], self.h0[i]
        h = h0 + k * ds
        straight = np.abs(k) < 1e-12
        ks = np.where(straight, 1.0, k)
        x = np.where(straight, self.x0[i] + ds * np.cos(h0), self.x0[i] + (np.sin(h) - np.sin(h0)) / ks)
        y = np.where(straight, self.y0[i] + ds * np.sin(h0), self.y0[i] - (np.cos(h) - np.cos(h0)) / ks)
        return np.stack([x, y], axis=1), h

    def offset(self, s0: float, s1: float, lateral: float, spacing: float) -> np.ndarray:
        """The curve at constant lateral offset over ``[s0, s1]``, points <= ``spacing`` apart."""
        return self.offsets(s0, s1, [lateral], spacing)[0]

    def offsets(self, s0: float, s1: float, laterals: list[float], spacing: float) -> list[np.ndarray]:
        """Curves at each lateral offset over ``[s0, s1]`` on one shared grid of ``sigma``,
        fine enough that every curve's points are <= ``spacing`` apart."""
        stretch = 1.0 + max(abs(o) for o in laterals) * self.max_curvature
        n = max(int(np.ceil((s1 - s0) * stretch / spacing)), 1) + 1
        p, h = self.evaluate(np.linspace(s0, s1, n))
        normal = np.stack([-np.sin(h), np.cos(h)], axis=1)
        return [p + o * normal for o in laterals]


def hermite(p0: np.ndarray, d0: np.ndarray, p1: np.ndarray, d1: np.ndarray, spacing: float) -> np.ndarray:
    """Cubic Hermite curve from ``p0`` (unit direction ``d0``) to ``p1`` (direction ``d1``).

    The tangent magnitude makes a symmetric turn a near-exact circular arc
    (``2 tan(phi/4) / sin(phi/2)`` times the chord for a turn of angle phi; the chord when straight).
    """
    chord = float(np.linalg.norm(p1 - p0))
    phi = abs(float(np.arctan2(d0[0] * d1[1] - d0[1] * d1[0], d0 @ d1)))
    scale = 1.0 if phi < 1e-6 else 2.0 * np.tan(phi / 4) / np.sin(phi / 2)
    m = chord * scale
    t = np.linspace(0.0, 1.0, max(int(np.ceil(2.0 * chord * scale / spacing)), 4) + 1)[:, None]
    h00, h10, h01, h11 = 2 * t**3 - 3 * t**2 + 1, t**3 - 2 * t**2 + t, -2 * t**3 + 3 * t**2, t**3 - t**2
    fine = h00 * p0 + h10 * m * d0 + h01 * p1 + h11 * m * d1
    return resample_polyline(fine, spacing)


def hermite_batch(p0: np.ndarray, d0: np.ndarray, p1: np.ndarray, d1: np.ndarray,
                  spacing: float) -> tuple[list[np.ndarray], np.ndarray]:
    """Many cubic Hermite curves at once (same tangent rule as :func:`hermite`), each sampled
    uniformly in its parameter with points about ``0.8 * spacing`` apart; also returns each
    curve's largest curvature (1/m), computed analytically."""
    d0 = d0 / np.linalg.norm(d0, axis=1, keepdims=True)
    d1 = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    chord = np.linalg.norm(p1 - p0, axis=1)
    phi = np.abs(np.arctan2(d0[:, 0] * d1[:, 1] - d0[:, 1] * d1[:, 0], np.sum(d0 * d1, axis=1)))
    bent = phi > 1e-6
    half = np.where(bent, phi / 2, 1.0)
    scale = np.where(bent, 2.0 * np.tan(phi / 4) / np.sin(half), 1.0)
    arc = chord * np.where(bent, half / np.sin(half), 1.0)  # length of the matching circular arc
    m = (chord * scale)[:, None]
    n = np.maximum(np.ceil(arc / (0.8 * spacing)).astype(np.int64), 4) + 1
    curve = np.repeat(np.arange(len(n)), n)
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    t = ((np.arange(n.sum()) - start[curve]) / (n[curve] - 1))[:, None]
    a0, b0, a1, b1 = p0[curve], m[curve] * d0[curve], p1[curve], m[curve] * d1[curve]
    t2, t3 = t * t, t * t * t
    xy = (2 * t3 - 3 * t2 + 1) * a0 + (t3 - 2 * t2 + t) * b0 + (-2 * t3 + 3 * t2) * a1 + (t3 - t2) * b1
    v = (6 * t2 - 6 * t) * a0 + (3 * t2 - 4 * t + 1) * b0 + (-6 * t2 + 6 * t) * a1 + (3 * t2 - 2 * t) * b1
    acc = (12 * t - 6) * a0 + (6 * t - 4) * b0 + (-12 * t + 6) * a1 + (6 * t - 2) * b1
    speed = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
    kappa = np.abs(v[:, 0] * acc[:, 1] - v[:, 1] * acc[:, 0]) / speed**3
    xy[start] = p0  # exact end points, so lanes join without gaps
    xy[start + n - 1] = p1
    return np.split(xy, start[1:]), np.maximum.reduceat(kappa, start)


def round_corners(poly: np.ndarray, radius: float, samples: int = 9) -> np.ndarray:
    """``poly`` with every interior corner replaced by a smooth fillet: a quadratic Bezier
    (``samples`` points) between the points ``radius * tan(turn / 2)`` before and after the
    corner (at most half of either segment)."""
    if len(poly) < 3:
        return poly
    a, v, b = poly[:-2], poly[1:-1], poly[2:]
    d0, d1 = v - a, b - v
    l0, l1 = np.hypot(d0[:, 0], d0[:, 1]), np.hypot(d1[:, 0], d1[:, 1])
    turn = np.abs(np.arctan2(d0[:, 0] * d1[:, 1] - d0[:, 1] * d1[:, 0], np.sum(d0 * d1, axis=1)))
    cut = np.minimum(radius * np.tan(turn / 2), 0.5 * np.minimum(l0, l1))[:, None, None]
    p0 = (v - d0 / l0[:, None] * cut[:, :, 0])[:, None, :]
    p2 = (v + d1 / l1[:, None] * cut[:, :, 0])[:, None, :]
    t = np.linspace(0.0, 1.0, samples)[None, :, None]
    fillets = (1 - t) ** 2 * p0 + 2 * t * (1 - t) * v[:, None, :] + t**2 * p2
    out = np.concatenate([poly[:1], fillets.reshape(-1, 2), poly[-1:]], axis=0)
    step = np.diff(out, axis=0)
    return out[np.concatenate([[True], np.hypot(step[:, 0], step[:, 1]) > 1e-9])]  # no repeated points


def unit(angle: float) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])


# ---- signal plans -----------------------------------------------------------------------------
@dataclass
class SignalPlan:
    """Fixed-time signal phases: group ``g`` is green on ``[green_on, green_off)`` of each
    cycle, yellow on ``[green_off, yellow_off)`` and red otherwise. ``offset`` is the cycle
    time at simulation time 0."""

    cycle: float = 1.0
    green_on: np.ndarray = field(default_factory=lambda: np.zeros(0))
    green_off: np.ndarray = field(default_factory=lambda: np.zeros(0))
    yellow_off: np.ndarray = field(default_factory=lambda: np.zeros(0))
    offset: float = 0.0

    @property
    def num_groups(self) -> int:
        return len(self.green_on)

    def states(self, times: np.ndarray) -> np.ndarray:
        """``[G, T]`` light state (LIGHT_GREEN / YELLOW / RED) of each group at ``times``."""
        c = np.mod(np.asarray(times, dtype=np.float64)[None, :] + self.offset, self.cycle)
        on, off, yoff = self.green_on[:, None], self.green_off[:, None], self.yellow_off[:, None]
        out = np.where((c >= off) & (c < yoff), LIGHT_YELLOW, LIGHT_RED)
        return np.where((c >= on) & (c < off), LIGHT_GREEN, out).astype(np.int8)

    def choose_offset(self, group: int, red: bool, rng: np.random.Generator) -> None:
        """Set ``offset`` so that ``group`` starts red (``red``) or not red, uniformly within that."""
        if self.num_groups == 0:
            self.offset = 0.0
            return
        on, yoff = float(self.green_on[group]), float(self.yellow_off[group])
        go_len = yoff - on
        if red:
            self.offset = float(np.mod(yoff + rng.uniform(0.0, self.cycle - go_len), self.cycle))
        else:
            self.offset = float(on + rng.uniform(0.0, go_len))


def sequential_plan(green: np.ndarray, yellow: float, all_red: float) -> SignalPlan:
    """Groups served one after the other: green, yellow, all-red, next group."""
    durations = green + yellow + all_red
    on = np.concatenate([[0.0], np.cumsum(durations)[:-1]])
    return SignalPlan(cycle=float(durations.sum()), green_on=on, green_off=on + green,
                      yellow_off=on + green + yellow)


# ---- the world --------------------------------------------------------------------------------
@dataclass
class Crossing:
    """A line pedestrians cross the road along, from sidewalk to sidewalk."""

    start: np.ndarray  # [2]
    end: np.ndarray  # [2]
    half_width: float  # m, half the crosswalk width (a nominal value for jaywalking)
    is_crosswalk: bool


@dataclass
class World:
    """A built map in its local frame plus what the traffic simulation needs."""

    family: str
    urban: bool
    lanes: list[np.ndarray] = field(default_factory=list)
    lane_width: list[float] = field(default_factory=list)
    lane_speed_limit: list[float] = field(default_factory=list)
    lane_is_connector: list[bool] = field(default_factory=list)
    lane_left: list[int] = field(default_factory=list)
    lane_right: list[int] = field(default_factory=list)
    lane_turn: list[int] = field(default_factory=list)
    lane_curvature: list[float] = field(default_factory=list)  # largest curvature of connectors
    lane_signal: list[int] = field(default_factory=list)  # signal group at the lane's end, -1 none
    successors: list[list[int]] = field(default_factory=list)
    lines: list[np.ndarray] = field(default_factory=list)
    line_type: list[int] = field(default_factory=list)
    crosswalks: list[np.ndarray] = field(default_factory=list)
    areas: list[np.ndarray] = field(default_factory=list)
    stop_lines: list[np.ndarray] = field(default_factory=list)
    stop_line_lane: list[int] = field(default_factory=list)
    signals: SignalPlan = field(default_factory=SignalPlan)
    ego_starts: list[tuple[int, float, float]] = field(default_factory=list)  # (lane, s_lo, s_hi)
    spawn_lanes: list[int] = field(default_factory=list)  # lanes traffic is spawned on
    curb_lanes: list[int] = field(default_factory=list)  # rightmost lanes next to a kerb (urban)
    sidewalks: list[np.ndarray] = field(default_factory=list)
    crossings: list[Crossing] = field(default_factory=list)
    signal_crossing: int = -1  # group whose red phase is the pedestrian phase of a crossing

    # ---- construction helpers -------------------------------------------------------------
    def add_lane(self, xy: np.ndarray, width: float, limit: float, *, connector: bool = False,
                 turn: int = TURN_NONE, curvature: float = 0.0) -> int:
        self.lanes.append(xy)
        self.lane_width.append(width)
        self.lane_speed_limit.append(limit)
        self.lane_is_connector.append(connector)
        self.lane_left.append(NO_LANE)
        self.lane_right.append(NO_LANE)
        self.lane_turn.append(turn)
        self.lane_curvature.append(float(curvature))
        self.lane_signal.append(-1)
        self.successors.append([])
        return len(self.lanes) - 1

    def link(self, a: int, b: int) -> None:
        self.successors[a].append(b)

    def add_stop_line(self, lane: int, group: int) -> None:
        """A stop line across the end of ``lane``, controlled by signal ``group``."""
        xy = self.lanes[lane]
        d = xy[-1] - xy[-2]
        n = np.array([-d[1], d[0]]) / np.linalg.norm(d) * self.lane_width[lane] / 2
        self.stop_lines.append(np.stack([xy[-1] - n, xy[-1] + n]))
        self.stop_line_lane.append(lane)
        self.lane_signal[lane] = group

    # ---- derived arrays -------------------------------------------------------------------
    def finish(self) -> None:
        """Compute the per-lane arrays the simulation uses (lengths, curve speeds...)."""
        self.lane_offsets = np.zeros(len(self.lanes) + 1, np.int64)
        self.lane_offsets[1:] = np.cumsum([len(p) for p in self.lanes])
        self.lane_xy = np.concatenate(self.lanes, axis=0)
        seg = np.linalg.norm(np.diff(self.lane_xy, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        first, last = self.lane_offsets[:-1], self.lane_offsets[1:] - 1
        self.lane_length = cum[last] - cum[first]
        self.num_lanes = len(self.lanes)
        self.vertex_lane = np.repeat(np.arange(self.num_lanes), np.diff(self.lane_offsets))
        self.vertex_s = cum - cum[first][self.vertex_lane]  # arc length within the vertex's lane
        self._hits: dict[int, list[tuple[int, float, float]]] = {}
        self._routes: dict[int, tuple[list[tuple[int, ...]], list[float]]] = {}
        self._seg_mid: tuple[np.ndarray, np.ndarray] | None = None  # lane segment midpoints

    def routes(self, lane: int, turn_weight: dict[int, float]) -> tuple[list[tuple[int, ...]], list[float]]:
        """Every successor chain from ``lane`` to the map's edge, with its probability when each
        branch is chosen in proportion to ``turn_weight`` of its turn (cached)."""
        if lane not in self._routes:
            succ = self.successors[lane]
            if not succ:
                self._routes[lane] = ([(lane,)], [1.0])
            else:
                wts = np.array([turn_weight.get(self.lane_turn[j], 1.0) for j in succ]) + 1e-12
                wts = wts / wts.sum()
                chains, probs = [], []
                for j, wj in zip(succ, wts):
                    sub, sub_p = self.routes(j, turn_weight)
                    chains += [(lane, *c) for c in sub]
                    probs += [float(wj * q) for q in sub_p]
                self._routes[lane] = (chains, probs)
        return self._routes[lane]

    def lane_ranges_in_disc(self, center: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """``[L]`` smallest and largest arc length of each lane's vertices within ``radius`` of
        ``center`` (both nan for a lane entirely outside)."""
        d2 = np.sum((self.lane_xy - center) ** 2, axis=1)
        inside = d2 <= radius * radius
        first = self.lane_offsets[:-1]
        lo = np.minimum.reduceat(np.where(inside, self.vertex_s, np.inf), first)
        hi = np.maximum.reduceat(np.where(inside, self.vertex_s, -np.inf), first)
        none = ~np.isfinite(lo)
        return np.where(none, np.nan, lo), np.where(none, np.nan, hi)

    def crossing_hits(self, index: int) -> list[tuple[int, float, float]]:
        """Where lane centerlines cross crossing ``index``: (lane, arc length in the lane,
        distance along the crossing from its start), at most one hit per lane (cached)."""
        if index not in self._hits:
            self._hits[index] = _segment_hits(self, self.crossings[index])
        return self._hits[index]



def _segment_hits(w: World, c: Crossing) -> list[tuple[int, float, float]]:
    """Intersections of the crossing line with the lane centerline segments near it."""
    if w._seg_mid is None:
        inside = w.vertex_lane[:-1] == w.vertex_lane[1:]  # segments within one lane
        mid = 0.5 * (w.lane_xy[:-1] + w.lane_xy[1:])
        w._seg_mid = (np.where(inside, mid[:, 0], np.inf), mid[:, 1].copy())
    mx, my = w._seg_mid
    centre, half = 0.5 * (c.start + c.end), 0.5 * np.abs(c.end - c.start) + 1.0  # segments are <= 1 m
    near = np.flatnonzero(np.abs(mx - centre[0]) <= half[0])
    near = near[np.abs(my[near] - centre[1]) <= half[1]]
    if len(near) == 0:
        return []
    a, q = w.lane_xy[near], w.lane_xy[near + 1] - w.lane_xy[near]
    p, r = c.start, c.end - c.start
    denom = q[:, 0] * r[1] - q[:, 1] * r[0]
    ap = p - a
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ap[:, 0] * r[1] - ap[:, 1] * r[0]) / denom  # along the lane segment
        u = (ap[:, 0] * q[:, 1] - ap[:, 1] * q[:, 0]) / denom  # along the crossing
    hit = (np.abs(denom) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    out: list[tuple[int, float, float]] = []
    seen: set[int] = set()
    L = float(np.linalg.norm(r))
    for i in np.flatnonzero(hit):
        seg = near[i]
        lane = int(w.vertex_lane[seg])
        if lane not in seen:
            seen.add(lane)
            out.append((lane, float(w.vertex_s[seg] + t[i] * np.linalg.norm(q[i])), float(u[i] * L)))
    return out


# ---- roads ------------------------------------------------------------------------------------
@dataclass
class Road:
    """Lane ids of one road: ``fwd[piece][k]`` along the reference, ``bwd[piece][k]`` against it
    (pieces in driving order, ``k = 0`` innermost), and the lateral offsets of its kerbs."""

    ref: Reference
    width: float
    fwd: list[list[int]]
    bwd: list[list[int]]
    right_edge: float  # lateral offset of the kerb on the forward side (negative)
    left_edge: float  # lateral offset of the kerb on the opposite side (positive)


def add_road(w: World, ref: Reference, n_fwd: int, n_bwd: int, width: float, limit: float,
             spacing: float, line_spacing: float, *, fwd_breaks: tuple[float, ...] = (),
             bwd_breaks: tuple[float, ...] = (), stop_group: int = -1, bwd_stop_at_end: int = -1,
             draw_lines: bool = True) -> Road:
    """Add a road along ``ref``: lanes (cut into pieces at the breaks, successors linked, stop
    lines at the breaks when ``stop_group >= 0``), neighbours, road edges and lane boundaries.

    ``bwd_stop_at_end >= 0`` puts a stop line of that group at the end of the opposite lanes
    (used by intersection arms, whose opposite lanes are the approaches).
    """
    centre = 0.0 if n_bwd > 0 else n_fwd * width / 2.0
    fwd_off = [centre - (k + 0.5) * width for k in range(n_fwd)]
    bwd_off = [(k + 0.5) * width for k in range(n_bwd)]
    L = ref.length
    road = Road(ref, width, [], [], centre - n_fwd * width, n_bwd * width if n_bwd else centre)
    road.fwd.extend(_lane_pieces(w, ref, [0.0, *sorted(fwd_breaks), L], fwd_off, width, limit, spacing, stop_group,
                                 against=False))
    if n_bwd:
        road.bwd.extend(_lane_pieces(w, ref, [L, *sorted(bwd_breaks, reverse=True), 0.0], bwd_off, width, limit,
                                     spacing, stop_group, against=True))
    if bwd_stop_at_end >= 0 and road.bwd:
        for a in road.bwd[-1]:
            w.add_stop_line(a, bwd_stop_at_end)
    if draw_lines:
        sp = line_spacing if ref.max_curvature > 0 else L
        bounds = [centre - k * width for k in range(1, n_fwd)] + [k * width for k in range(1, n_bwd)]
        bounds += [0.0] if n_bwd else []
        w.lines.extend(ref.offsets(0.0, L, [road.right_edge, road.left_edge, *bounds], sp))
        w.line_type.extend([ROAD_EDGE, ROAD_EDGE] + [LANE_BOUNDARY] * len(bounds))
    return road


def _lane_pieces(w: World, ref: Reference, cuts: list[float], offsets: list[float], width: float, limit: float,
                 spacing: float, stop_group: int, against: bool) -> list[list[int]]:
    """The lanes of one direction at lateral ``offsets``, piece ``p`` between the arc lengths
    ``cuts[p]`` and ``cuts[p + 1]`` (in driving order; ``against``: against the reference), each
    piece linked to the one before it, with stop lines of ``stop_group`` (>= 0) at the joints."""
    pieces: list[list[int]] = []
    for p in range(len(cuts) - 1):
        if against:
            lines = [xy[::-1].copy() for xy in ref.offsets(cuts[p + 1], cuts[p], offsets, spacing)]
        else:
            lines = ref.offsets(cuts[p], cuts[p + 1], offsets, spacing)
        ids = [w.add_lane(xy, width, limit) for xy in lines]
        _neighbours(w, ids)
        for a, b in zip(pieces[-1] if pieces else [], ids):
            w.link(a, b)
            if stop_group >= 0:
                w.add_stop_line(a, stop_group)
        pieces.append(ids)
    return pieces


def _neighbours(w: World, ids: list[int]) -> None:
    """Lanes ``ids`` (innermost first, same direction): the inner one is the left neighbour."""
    for k, i in enumerate(ids):
        w.lane_left[i] = ids[k - 1] if k > 0 else NO_LANE
        w.lane_right[i] = ids[k + 1] if k + 1 < len(ids) else NO_LANE


def _lane_counts(cfg: SyntheticConfig, rng: np.random.Generator, oncoming: bool) -> tuple[int, int]:
    """Lanes per direction (forward, opposite); opposite is 0 for a one-way road."""
    counts, weights = cfg.road.lanes_per_direction, list(cfg.road.lanes_per_direction_weights)
    n_fwd = counts[pick(rng, weights)]
    if not oncoming:
        return n_fwd, 0
    if rng.random() < cfg.road.oncoming_same_lanes_prob:
        return n_fwd, n_fwd
    return n_fwd, counts[pick(rng, weights)]


def _sidewalks(w: World, road: Road, offset: float, cfg: SyntheticConfig, s0: float = 0.0,
               s1: float | None = None, right_s0: float | None = None) -> None:
    """Sidewalks beside both edges of ``road`` over [s0, s1]; the right one starts at
    ``right_s0`` where something (a merging ramp) occupies its side before that."""
    s1 = road.ref.length if s1 is None else s1
    r0 = s0 if right_s0 is None else right_s0
    for a, side in ((r0, road.right_edge - offset), (s0, road.left_edge + offset)):
        if s1 - a > 1.0:
            sp = cfg.line_spacing if road.ref.max_curvature > 0 else s1 - a
            w.sidewalks.append(road.ref.offset(a, s1, side, sp))


def _crossing_at(road: Road, sigma: float, offset: float, half_width: float, is_crosswalk: bool) -> Crossing:
    """A crossing of ``road`` at ``sigma`` from the forward-side sidewalk to the other one."""
    p, h = road.ref.evaluate(np.array([sigma]))
    n = np.array([-np.sin(h[0]), np.cos(h[0])])
    return Crossing(p[0] + n * (road.right_edge - offset), p[0] + n * (road.left_edge + offset),
                    half_width, is_crosswalk)


def _curb_and_spawn(w: World, road: Road, urban: bool) -> None:
    for pieces in (road.fwd, road.bwd):
        for ids in pieces:
            w.spawn_lanes.extend(ids)
            if urban:
                w.curb_lanes.append(ids[-1])


# ---- families ---------------------------------------------------------------------------------
def build_straight(cfg: SyntheticConfig, rng: np.random.Generator) -> World:
    """A straight multi-lane road, optionally two-way, optionally a signalised mid-block crosswalk."""
    c = cfg.straight
    limit = c.speed_limit.sample(rng)
    urban = limit <= cfg.road.urban_speed_limit
    w = World("straight", urban)
    width = cfg.road.lane_width.sample(rng)
    n_fwd, n_bwd = _lane_counts(cfg, rng, rng.random() < cfg.road.oncoming_prob)
    length = c.length.sample(rng)
    ref = Reference(np.zeros(2), 0.0, [(length, 0.0)])
    sw_off = cfg.road.sidewalk_offset.sample(rng)
    crosswalk = urban and rng.random() < c.crosswalk_prob
    if crosswalk:
        sig = c.crosswalk_position.sample(rng) * length
        cw = c.crosswalk_width.sample(rng)
        fwd_b, bwd_b = (sig - cw / 2 - c.stop_line_gap,), (sig + cw / 2 + c.stop_line_gap,)
        # One group for both directions: road green, yellow, then the pedestrian phase (road red).
        green = np.array([cfg.signals.green_s.sample(rng)])
        w.signals = sequential_plan(green, cfg.signals.yellow_s, cfg.signals.pedestrian_phase_s.sample(rng))
        w.signal_crossing = 0
        road = add_road(w, ref, n_fwd, n_bwd, width, limit, cfg.lane_spacing, cfg.line_spacing,
                        fwd_breaks=fwd_b, bwd_breaks=bwd_b if n_bwd else (), stop_group=0)
        w.crosswalks.append(np.array([[sig - cw / 2, road.right_edge], [sig + cw / 2, road.right_edge],
                                      [sig + cw / 2, road.left_edge], [sig - cw / 2, road.left_edge]]))
        w.crossings.append(_crossing_at(road, sig, sw_off, cw / 2, True))
    else:
        road = add_road(w, ref, n_fwd, n_bwd, width, limit, cfg.lane_spacing, cfg.line_spacing)
    _road_common(w, road, cfg, rng, sw_off)
    w.finish()
    return w


def build_curved(cfg: SyntheticConfig, rng: np.random.Generator) -> World:
    """Straight lead-in, an arc of radius 40-400 m (left or right), straight lead-out."""
    c = cfg.curved
    radius = c.radius.sample(rng)
    limit = float(min(c.speed_limit.sample(rng), np.sqrt(c.max_lateral_acc * radius)))
    limit = max(limit, c.speed_limit.lo)
    urban = limit <= cfg.road.urban_speed_limit
    w = World("curved", urban)
    width = cfg.road.lane_width.sample(rng)
    n_fwd, n_bwd = _lane_counts(cfg, rng, rng.random() < cfg.road.oncoming_prob)
    angle = min(np.deg2rad(c.turn_angle_deg.sample(rng)), c.max_arc_length / radius)
    sign = 1.0 if rng.random() < c.left_prob else -1.0
    pieces = [(c.lead_in.sample(rng), 0.0), (radius * angle, sign / radius), (c.lead_out, 0.0)]
    ref = Reference(np.zeros(2), 0.0, pieces)
    road = add_road(w, ref, n_fwd, n_bwd, width, limit, cfg.lane_spacing, cfg.line_spacing)
    _road_common(w, road, cfg, rng, cfg.road.sidewalk_offset.sample(rng))
    w.finish()
    return w


def _road_common(w: World, road: Road, cfg: SyntheticConfig, rng: np.random.Generator, sw_off: float) -> None:
    """Ego starts, spawn lanes, kerbs, sidewalks and jaywalking crossings of a plain road."""
    starts = list(road.fwd[0]) + (list(road.bwd[0]) if road.bwd else [])
    lo, hi = cfg.ego.start_s.lo, cfg.ego.start_s.hi
    w.ego_starts = [(i, lo, hi) for i in starts]
    _curb_and_spawn(w, road, w.urban)
    if w.urban:
        _sidewalks(w, road, sw_off, cfg)
        if rng.random() < cfg.pedestrians.jaywalk_prob:
            sig = cfg.pedestrians.jaywalk_position.sample(rng) * road.ref.length
            w.crossings.append(_crossing_at(road, sig, sw_off, cfg.pedestrians.jaywalk_half_width, False))


def build_merge(cfg: SyntheticConfig, rng: np.random.Generator) -> World:
    """A main road whose rightmost lane is joined by a converging on-ramp lane."""
    c = cfg.merge
    limit = c.speed_limit.sample(rng)
    w = World("merge", limit <= cfg.road.urban_speed_limit)
    width = cfg.road.lane_width.sample(rng)
    n_fwd, n_bwd = _lane_counts(cfg, rng, rng.random() < cfg.road.oncoming_prob)
    length = c.length.sample(rng)
    x_m = c.merge_position.sample(rng)
    ref = Reference(np.zeros(2), 0.0, [(length, 0.0)])
    road = add_road(w, ref, n_fwd, n_bwd, width, limit, cfg.lane_spacing, cfg.line_spacing,
                    fwd_breaks=(x_m,), draw_lines=False)
    y_r = road.right_edge + width / 2  # centre of the rightmost forward lane
    ramp_len, ramp_off = c.ramp_length.sample(rng), c.ramp_offset.sample(rng)
    p0, p1 = np.array([x_m - ramp_len, y_r - ramp_off]), np.array([x_m, y_r])
    d0 = np.array([ramp_len, 2.0 * ramp_off])
    d0 /= np.linalg.norm(d0)
    curve = hermite(p0, d0, p1, np.array([1.0, 0.0]), cfg.lane_spacing)
    lead = resample_polyline(np.stack([p0 - d0 * c.ramp_lead_in, p0]), cfg.lane_spacing)
    ramp_xy = np.concatenate([lead[:-1], curve], axis=0)
    ramp = w.add_lane(ramp_xy, width, limit)
    w.link(ramp, road.fwd[1][-1])
    # Lines: main-road kerbs and boundaries; the ramp's kerbs meet the main road at the gore.
    tang = np.gradient(ramp_xy, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    nrm = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    ramp_left, ramp_right = ramp_xy + nrm * width / 2, ramp_xy - nrm * width / 2
    gore = int(np.argmax(ramp_left[:, 1] >= road.right_edge - 1e-6)) or len(ramp_xy) - 1
    x_gore = float(ramp_left[gore, 0])
    for pts, kind in ((np.array([[0.0, road.right_edge], [x_gore, road.right_edge]]), ROAD_EDGE),
                      (ramp_left[:gore + 1], ROAD_EDGE), (ramp_right, ROAD_EDGE),
                      (np.array([[x_m, road.right_edge], [length, road.right_edge]]), ROAD_EDGE),
                      (np.array([[0.0, road.left_edge], [length, road.left_edge]]), ROAD_EDGE)):
        w.lines.append(pts)
        w.line_type.append(kind)
    centre = road.right_edge + n_fwd * width
    bounds = [centre - k * width for k in range(1, n_fwd)] + [k * width for k in range(1, n_bwd)]
    for o in bounds + ([0.0] if n_bwd else []):
        w.lines.append(np.array([[0.0, o], [length, o]]))
        w.line_type.append(LANE_BOUNDARY)
    lo, hi = cfg.ego.start_s.lo, cfg.ego.start_s.hi
    if rng.random() < c.ramp_ego_prob:
        ramp_length = float(np.linalg.norm(np.diff(ramp_xy, axis=0), axis=1).sum())
        w.ego_starts = [(ramp, 0.0, max(ramp_length - c.ego_ramp_end_clearance, 1.0))]
    else:
        w.ego_starts = [(i, lo, min(hi, x_m - c.ego_merge_clearance)) for i in road.fwd[0]]
    _curb_and_spawn(w, road, w.urban)
    w.spawn_lanes.append(ramp)
    if w.urban:  # no right sidewalk across the ramp
        _sidewalks(w, road, cfg.road.sidewalk_offset.sample(rng), cfg, right_s0=x_m)
    w.finish()
    return w


def build_intersection(cfg: SyntheticConfig, rng: np.random.Generator, arms: int = 4) -> World:
    """A signalised 4-way (``arms=4``) or T (``arms=3``) intersection of straight arms.

    Arm ``a`` points along angle ``a * 90 deg``; its forward lanes leave the box, its opposite
    lanes approach it and end at a stop line. Connector lanes join approaches to exits (straight,
    left, right); the box and the stretch between stop lines and box are ``area`` polygons.
    """
    c = cfg.intersection
    limit = c.speed_limit.sample(rng)
    w = World("intersection4" if arms == 4 else "intersection_t", True)
    width = cfg.road.lane_width.sample(rng)
    present = [True] * 4
    if arms == 3:
        present[int(rng.integers(4))] = False
    # Lane counts per axis and direction: n_out[a] lanes leave along arm a, n_in[a] approach on it.
    n_out, n_in = [0] * 4, [0] * 4
    for a in (0, 1):
        n_ab, n_ba = _lane_counts(cfg, rng, True)
        n_out[a], n_in[a + 2] = n_ab, n_ab
        n_out[a + 2], n_in[a] = n_ba, n_ba
    u = [unit(a * np.pi / 2) for a in range(4)]
    nrm = [unit(a * np.pi / 2 + np.pi / 2) for a in range(4)]
    half = max(max(n_in[a], n_out[a]) * width for a in range(4) if present[a])
    b = half + c.box_margin.sample(rng)
    sw_off = cfg.road.sidewalk_offset.sample(rng)
    arm_len = c.arm_length.sample(rng)
    approaches = [a for a in range(4) if present[a]]
    green = cfg.signals.green_s.sample(rng, len(approaches))
    w.signals = sequential_plan(np.asarray(green), cfg.signals.yellow_s, cfg.signals.all_red_s)
    group = {a: g for g, a in enumerate(approaches)}
    roads: dict[int, Road] = {}
    r_stop: dict[int, float] = {}
    for a in approaches:
        cw = c.crosswalk_width.sample(rng) if rng.random() < c.crosswalk_prob else 0.0
        r_stop[a] = b + (c.crosswalk_gap + cw if cw else 0.0) + c.stop_line_gap
        ref = Reference(u[a] * r_stop[a], a * np.pi / 2, [(b + arm_len - r_stop[a], 0.0)])
        road = add_road(w, ref, n_out[a], n_in[a], width, limit, cfg.lane_spacing, cfg.line_spacing,
                        bwd_stop_at_end=group[a], draw_lines=False)
        roads[a] = road
        w_out, w_in = n_out[a] * width, n_in[a] * width
        r_end = b + arm_len
        for o in [-k * width for k in range(1, n_out[a])] + [k * width for k in range(1, n_in[a])] + [0.0]:
            w.lines.append(np.stack([u[a] * r_stop[a] + nrm[a] * o, u[a] * r_end + nrm[a] * o]))
            w.line_type.append(LANE_BOUNDARY)
        # Stub of drivable area between the box and the stop line.
        w.areas.append(_rect(u[a], nrm[a], b - 0.01, r_stop[a] + 0.01, -w_out, w_in))
        if cw:
            r0 = b + c.crosswalk_gap
            w.crosswalks.append(_rect(u[a], nrm[a], r0, r0 + cw, -w_out, w_in))
            rc = r0 + cw / 2
            w.crossings.append(Crossing(u[a] * rc - nrm[a] * (w_out + sw_off), u[a] * rc + nrm[a] * (w_in + sw_off),
                                        cw / 2, True))
        w.spawn_lanes.extend(road.fwd[0] + road.bwd[0])
        w.curb_lanes.extend([road.fwd[0][-1], road.bwd[0][-1]])
        dist = cfg.ego.intersection_distance
        approach_len = arm_len + b - r_stop[a]
        w.ego_starts.extend((i, max(approach_len - dist.hi, 0.0), max(approach_len - dist.lo, 0.0))
                            for i in road.bwd[0])
    w.areas.append(_rect(u[0], nrm[0], -b, b, -b, b))
    _connectors(w, roads, approaches, u, n_in, n_out, cfg)
    _intersection_kerbs(w, approaches, u, nrm, n_in, n_out, width, b, arm_len, sw_off,
                        cfg.pedestrians.corner_radius)
    w.finish()
    return w


def _rect(u: np.ndarray, n: np.ndarray, r0: float, r1: float, l0: float, l1: float) -> np.ndarray:
    """Rectangle ``{r u + l n : r in [r0, r1], l in [l0, l1]}`` as a 4-vertex polygon."""
    return np.stack([u * r0 + n * l0, u * r1 + n * l0, u * r1 + n * l1, u * r0 + n * l1])


def _connectors(w: World, roads: dict[int, Road], approaches: list[int], u: list[np.ndarray],
                n_in: list[int], n_out: list[int], cfg: SyntheticConfig) -> None:
    """Connector lanes through the box: straight (lane k -> lane k), left from the innermost
    approach lane, right from the outermost one; all curves evaluated in one batch."""
    limit = w.lane_speed_limit[roads[approaches[0]].fwd[0][0]]
    width = roads[approaches[0]].width
    specs: list[tuple[int, int, int]] = []  # (approach lane, exit lane, turn)
    for a in approaches:
        inc = roads[a].bwd[0]
        for e, turn in (((a + 2) % 4, TURN_STRAIGHT), ((a + 3) % 4, TURN_LEFT), ((a + 1) % 4, TURN_RIGHT)):
            if e not in roads:
                continue
            out = roads[e].fwd[0]
            if turn == TURN_STRAIGHT:
                specs += [(inc[k], out[min(k, len(out) - 1)], turn) for k in range(len(inc))]
            elif turn == TURN_LEFT:
                specs.append((inc[0], out[0], turn))
            else:
                specs.append((inc[-1], out[-1], turn))
    p0 = np.array([w.lanes[i][-1] for i, _, _ in specs])
    d0 = np.array([w.lanes[i][-1] - w.lanes[i][-2] for i, _, _ in specs])
    p1 = np.array([w.lanes[o][0] for _, o, _ in specs])
    d1 = np.array([w.lanes[o][1] - w.lanes[o][0] for _, o, _ in specs])
    curves, curvature = hermite_batch(p0, d0, p1, d1, cfg.connector_spacing)
    for (i, o, turn), xy, kappa in zip(specs, curves, curvature):
        k = w.add_lane(xy, width, limit, connector=True, turn=turn, curvature=kappa)
        w.link(i, k)
        w.link(k, o)


def _intersection_kerbs(w: World, approaches: list[int], u: list[np.ndarray], nrm: list[np.ndarray],
                        n_in: list[int], n_out: list[int], width: float, b: float, arm_len: float,
                        sw_off: float, corner_radius: float) -> None:
    """Road edges around the box corners between consecutive arms, and the sidewalks beside them."""
    r_end = b + arm_len
    for idx, a in enumerate(approaches):
        e = approaches[(idx + 1) % len(approaches)]
        steps = (e - a) % 4 or 4
        for off, store, kind in ((0.0, w.lines, True), (sw_off, w.sidewalks, False)):
            w_in, w_out = n_in[a] * width + off, n_out[e] * width + off
            pts = [u[a] * r_end + nrm[a] * w_in, u[a] * (b + off) + nrm[a] * w_in]
            for j in range(steps):
                q = (a + j) % 4
                pts.append(u[q] * (b + off) + nrm[q] * (b + off))
            pts += [u[e] * (b + off) - nrm[e] * w_out, u[e] * r_end - nrm[e] * w_out]
            store.append(np.stack(pts) if kind else round_corners(np.stack(pts), corner_radius))
            if kind:
                w.line_type.append(ROAD_EDGE)


FAMILY_BUILDERS = {
    "straight": build_straight,
    "curved": build_curved,
    "intersection4": lambda cfg, rng: build_intersection(cfg, rng, arms=4),
    "intersection_t": lambda cfg, rng: build_intersection(cfg, rng, arms=3),
    "merge": build_merge,
}


def build_world(family: str, cfg: SyntheticConfig, rng: np.random.Generator) -> World:
    """Build one map of ``family`` (a key of :data:`FAMILY_BUILDERS`)."""
    return FAMILY_BUILDERS[family](cfg, rng)


__all__ = ["World", "Crossing", "Reference", "SignalPlan", "Road", "build_world", "FAMILY_BUILDERS",
           "hermite", "sequential_plan"]
