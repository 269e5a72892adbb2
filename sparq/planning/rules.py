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
   centre is behind the ego's rear edge (ego frame at that step) and the headings differ by less
   than ``rear_end_max_heading_diff`` -- does not count: that agent is then judged on the steps
   before its first contact only.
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
``route.extension`` m beyond both ends, its segments split to at most ``route.vertex_spacing``
(new vertices on the segments: the geometry, arc length and heading do not change). The route
heading at a foot point is interpolated between vertex tangents, so points whose nearest point is
a vertex (outside a bend) get one well-defined heading whichever adjacent segment holds it.
Points are projected with a KD-tree search that is certified exact, falling back to brute force
where it cannot be (:class:`~sparq.scene.geometry.PolylineIndex`).

Rules 2-7 depend only on the map, the route, the lights and the plans, never on the agents:
:class:`MapRules` computes them once per (scene map, plans) for reuse across failures. Their
per-step terms are evaluated once per *distinct* plan state (:func:`distinct_states`: a tree's
plans share their first stage, ~16 instead of 256 states per stage-1 step) and gathered back.
The drivable-area raster covers the plans' footprints (:func:`drivable_area_for`).

The collision rule is kept per agent (:func:`collision_per_agent`, ``[N, A]``) so that removing or
adding one agent costs one column, and each (plan, agent) value is computed independently of the
other agents. Its fast path never evaluates what cannot matter: (1) agents whose centre stays
farther than ``clip`` plus both circumradii from the box of all plans' centres at every step are
dropped; (2) plans sharing their first steps (:class:`EgoFootprints`) are evaluated on that
prefix once per group, then each plan on its suffix knowing the prefix's value (which bounds the
suffix's search) and whether the prefix already had a contact; within each part (3) per (plan,
agent) and chunk of ``chunk_steps`` steps, the relative motion of the two centres is a line
segment up to both tracks' residuals, which bounds the box distance over the chunk from below and
above, and only chunks that can hold the pair's minimum (or, when contact is possible, its first
contact and the minimum before it) are kept; (4) per remaining step the axis separations bound
the distance from below, the step with the smallest bound gets its exact value first and only
steps whose bound is not above the best exact value follow; the separating-axis value is
*certified exact* for overlaps and face-to-point configurations, the corner-to-box distances are
computed for the other steps only. A contact is exactly a step whose separating-axis value is
<= 0, so the first contact needs no exact distance at all. :mod:`sparq.planning.reference`
computes the same definitions with plain loops.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, fields

import numpy as np
from omegaconf import DictConfig, OmegaConf

from sparq.config import require
from sparq.planning.plans import PHEADING, PSPEED, PX, PY, Plans
from sparq.scene.geometry import DrivableArea, PolylineIndex
from sparq.scene.model import LENGTH, LIGHT_RED, LIGHT_YELLOW, WIDTH, MapData, Scene, wrap_angle

RULE_NAMES = ("collision", "offroad", "traffic_light", "speed_limit", "progression",
              "route_centerline_distance", "route_alignment")
NUM_RULES = len(RULE_NAMES)
(COLLISION, OFFROAD, TRAFFIC_LIGHT, SPEED_LIMIT, PROGRESSION, ROUTE_CENTERLINE_DISTANCE,
 ROUTE_ALIGNMENT) = range(NUM_RULES)
MAP_RULE_NAMES = RULE_NAMES[1:]  # the rules that do not depend on the agents


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------
# (dataclass field, YAML section, YAML key)
_RULE_KEYS = (
    ("clip", None, "clip"),
    ("ignore_rear_end", "collision", "ignore_rear_end"),
    ("rear_end_max_heading_diff", "collision", "rear_end_max_heading_diff"),
    ("prune_slack", "collision", "prune_slack"),
    ("chunk_steps", "collision", "chunk_steps"),
    ("raster_resolution", "offroad", "raster_resolution"),
    ("raster_margin", "offroad", "raster_margin"),
    ("yellow_is_red", "traffic_light", "yellow_is_red"),
    ("speed_tolerance", "speed_limit", "tolerance"),
    ("progression_factor", "progression", "factor"),
    ("progression_clip", "progression", "clip"),
    ("centerline_tolerance", "route", "centerline_tolerance"),
    ("alignment_tolerance", "route", "alignment_tolerance"),
    ("alignment_min_speed", "route", "alignment_min_speed"),
    ("route_extension", "route", "extension"),
    ("route_extension_spacing", "route", "extension_spacing"),
    ("route_vertex_spacing", "route", "vertex_spacing"),
    ("projection_neighbours", "route", "projection_neighbours"),
)
_OTHER_SECTIONS = ("reward", "classes")  # read by sparq.planning.reward


@dataclass(frozen=True)
class RuleConfig:
    """Settings of the rules; defaults in ``conf/planner/rules.yaml`` (see its comments)."""

    clip: float
    ignore_rear_end: bool
    rear_end_max_heading_diff: float
    prune_slack: float
    chunk_steps: int
    raster_resolution: float
    raster_margin: float
    yellow_is_red: bool
    speed_tolerance: float
    progression_factor: float
    progression_clip: float | None
    centerline_tolerance: float
    alignment_tolerance: float
    alignment_min_speed: float
    route_extension: float
    route_extension_spacing: float
    route_vertex_spacing: float
    projection_neighbours: int

    def __post_init__(self) -> None:
        key = {f: (f"{s}.{k}" if s else k) for f, s, k in _RULE_KEYS}
        require(self.clip > 0, key["clip"], f"must be > 0, got {self.clip}")
        require(isinstance(self.ignore_rear_end, bool), key["ignore_rear_end"], "must be true or false")
        require(0 < self.rear_end_max_heading_diff <= np.pi, key["rear_end_max_heading_diff"],
                f"must be in (0, pi] rad, got {self.rear_end_max_heading_diff}")
        require(0 <= self.prune_slack < 1e-3, key["prune_slack"],
                f"must be in [0, 1e-3) m, got {self.prune_slack}")
        require(int(self.chunk_steps) == self.chunk_steps and self.chunk_steps >= 1, key["chunk_steps"],
                f"must be a positive integer, got {self.chunk_steps}")
        require(0 < self.raster_resolution <= 1.0, key["raster_resolution"],
                f"must be in (0, 1] m, got {self.raster_resolution}")
        require(self.raster_margin >= self.clip, key["raster_margin"],
                f"must be >= clip ({self.clip}) so that margins inside the raster saturate, "
                f"got {self.raster_margin}")
        require(isinstance(self.yellow_is_red, bool), key["yellow_is_red"], "must be true or false")
        require(self.speed_tolerance >= 0, key["speed_tolerance"], f"must be >= 0 m/s, got {self.speed_tolerance}")
        require(self.progression_factor >= 0, key["progression_factor"],
                f"must be >= 0, got {self.progression_factor}")
        require(self.progression_clip is None or self.progression_clip > 0, key["progression_clip"],
                f"must be > 0 m or null (the global clip), got {self.progression_clip}")
        require(self.centerline_tolerance > 0, key["centerline_tolerance"],
                f"must be > 0 m, got {self.centerline_tolerance}")
        require(self.alignment_tolerance > 0, key["alignment_tolerance"],
                f"must be > 0 rad, got {self.alignment_tolerance}")
        require(self.alignment_min_speed >= 0, key["alignment_min_speed"],
                f"must be >= 0 m/s, got {self.alignment_min_speed}")
        require(self.route_extension >= 0, key["route_extension"], f"must be >= 0 m, got {self.route_extension}")
        require(0 < self.route_extension_spacing <= 1.0, key["route_extension_spacing"],
                f"must be in (0, 1] m (route vertices are <= 1 m apart), got {self.route_extension_spacing}")
        require(0 < self.route_vertex_spacing <= 1.0, key["route_vertex_spacing"],
                f"must be in (0, 1] m, got {self.route_vertex_spacing}")
        require(int(self.projection_neighbours) == self.projection_neighbours and self.projection_neighbours >= 2,
                key["projection_neighbours"], f"must be an integer >= 2, got {self.projection_neighbours}")

    @classmethod
    def from_conf(cls, conf: DictConfig | dict) -> RuleConfig:
        """Build from ``load_conf("planner/rules")``; unknown or missing keys raise ``ConfigError``."""
        d = OmegaConf.to_container(conf, resolve=True) if isinstance(conf, DictConfig) else dict(conf)
        sections = {s for _, s, _ in _RULE_KEYS if s}
        for k in d:
            require(k == "clip" or k in sections or k in _OTHER_SECTIONS, k, "unknown rules config key")
        for s in sections:
            require(isinstance(d.get(s), dict), s, "missing section")
            known = {k for _, sec, k in _RULE_KEYS if sec == s}
            for k in d[s]:
                require(k in known, f"{s}.{k}", "unknown rules config key")
        kw = {}
        for f, s, k in _RULE_KEYS:
            src = d if s is None else d[s]
            require(k in src, f"{s}.{k}" if s else k, "missing rules config key")
            kw[f] = src[k]
        for f in fields(cls):
            if f.type in ("float", float) or (f.type == "float | None" and kw[f.name] is not None):
                kw[f.name] = float(kw[f.name])
        return cls(**kw)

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
def _separations(u, v, ub, vb, cr, sr, hl, hw, ql, qw):
    """Separations of boxes A (half dims ``hl, hw``) and B (``ql, qw``) along A's x and y and
    B's x and y edge normals, and their max, given B's centre in A's frame ``(u, v)``, A's centre
    in B's frame ``(-ub, -vb)`` and B's heading relative to A ``(cr, sr)``. The max is a lower
    bound on the signed distance, exact when <= 0 (separating-axis test)."""
    acr, asr = np.abs(cr), np.abs(sr)
    sx = np.abs(u) - hl - (ql * acr + qw * asr)
    sy = np.abs(v) - hw - (ql * asr + qw * acr)
    sxb = np.abs(ub) - ql - (hl * acr + hw * asr)
    syb = np.abs(vb) - qw - (hl * asr + hw * acr)
    return sx, sy, sxb, syb, np.maximum(np.maximum(sx, sy), np.maximum(sxb, syb))


def _gap_lower_bound(seps):
    """A lower bound on the signed distance at least as large as the separating-axis value
    ``seps[4]`` (equal to it for overlaps): where B's projections on both of A's axes miss A's,
    every point pair is at least ``sx`` apart along x and ``sy`` along y, hence ``hypot(sx, sy)``
    apart; likewise in B's frame."""
    sx, sy, sxb, syb, sep = (np.maximum(s, 0.0) for s in seps)
    return np.maximum(np.sqrt(sx * sx + sy * sy), np.sqrt(sxb * sxb + syb * syb)) + np.minimum(seps[4], 0.0)


def _certified(seps, u, v, ub, vb, cr, sr, hl, hw, ql, qw):
    """Whether the separating-axis value (``seps`` from :func:`_separations`) is certainly the
    signed distance: overlap, or a corner (or edge point) of one box that is extreme along a
    separating normal lies in front of the other box's face, so that the gap is attained along
    that normal."""
    sx, sy, sxb, syb, sep = seps
    sgc, sgs = np.sign(cr), np.sign(sr)
    cert = sep <= 0.0
    # B's point extreme towards A along A's x (resp. y) normal, its other coordinate.
    cert |= (sx > 0) & (np.abs(v - np.sign(u) * (sgc * ql * sr - sgs * qw * cr)) <= hw)
    cert |= (sy > 0) & (np.abs(u - np.sign(v) * (sgs * ql * cr - sgc * qw * sr)) <= hl)
    # A's point extreme towards B along B's normals (A's centre (-ub, -vb), relative heading -theta).
    cert |= (sxb > 0) & (np.abs(vb + np.sign(ub) * (sgc * hl * sr - sgs * hw * cr)) <= qw)
    cert |= (syb > 0) & (np.abs(ub + np.sign(vb) * (sgs * hl * cr - sgc * hw * sr)) <= ql)
    return cert


def _separation(u, v, ub, vb, cr, sr, hl, hw, ql, qw):
    """The separating-axis lower bound (:func:`_separations`) and whether it is certified exact
    (:func:`_certified`)."""
    seps = _separations(u, v, ub, vb, cr, sr, hl, hw, ql, qw)
    return seps[4], _certified(seps, u, v, ub, vb, cr, sr, hl, hw, ql, qw)


def _corner_gap(u, v, ub, vb, cr, sr, hl, hw, ql, qw):
    """Gap between separated boxes (arguments as :func:`_separation`): the smallest distance of a
    corner of either box to the other box."""
    s1 = np.array([1.0, 1.0, -1.0, -1.0])
    s2 = np.array([1.0, -1.0, 1.0, -1.0])
    e = (..., None)
    hl, hw, ql, qw = (np.asarray(x, dtype=np.float64)[e] for x in (hl, hw, ql, qw))
    cr, sr = cr[e], sr[e]
    # B's corners in A's frame, squared distance to A's box.
    gx = np.maximum(np.abs(u[e] + s1 * (ql * cr) - s2 * (qw * sr)) - hl, 0.0)
    gy = np.maximum(np.abs(v[e] + s1 * (ql * sr) + s2 * (qw * cr)) - hw, 0.0)
    d_b = np.min(gx * gx + gy * gy, axis=-1)
    # A's corners in B's frame (A's centre there is (-ub, -vb), relative heading -theta).
    gx = np.maximum(np.abs(s1 * (hl * cr) + s2 * (hw * sr) - ub[e]) - ql, 0.0)
    gy = np.maximum(np.abs(s2 * (hw * cr) - s1 * (hl * sr) - vb[e]) - qw, 0.0)
    d_a = np.min(gx * gx + gy * gy, axis=-1)
    return np.sqrt(np.minimum(d_a, d_b))


def _relative(dx, dy, c, s, cq, sq):
    """``(u, v, ub, vb, cr, sr)`` of :func:`_separation` from the centre offset B - A and both
    headings' cosines and sines."""
    return (c * dx + s * dy, c * dy - s * dx, cq * dx + sq * dy, cq * dy - sq * dx,
            c * cq + s * sq, c * sq - s * cq)


def box_signed_distance(p: np.ndarray, c: np.ndarray, s: np.ndarray, hl, hw,
                        q: np.ndarray, cq: np.ndarray, sq: np.ndarray, ql, qw) -> np.ndarray:
    """Exact signed distance between oriented boxes (broadcast over leading dimensions).

    Box A: centre ``p [..., 2]``, heading cosine/sine ``c, s``, half length/width ``hl, hw``;
    box B likewise. Positive: the gap between them (attained at a corner of one of them);
    negative: minus the penetration depth (the smallest translation that separates them, along
    one of the four edge normals).
    """
    rel = _relative(q[..., 0] - p[..., 0], q[..., 1] - p[..., 1], c, s, cq, sq)
    sep, _ = _separation(*rel, hl, hw, ql, qw)
    return np.where(sep > 0, _corner_gap(*rel, hl, hw, ql, qw), sep)


@dataclass(frozen=True, eq=False)
class EgoTracks:
    """Ego box tracks over one range of steps, with the summaries of their chunks of steps."""

    xy: np.ndarray  # [M, L, 2] box centres
    cos: np.ndarray  # [M, L]
    sin: np.ndarray  # [M, L]
    heading: np.ndarray  # [M, L]
    # Chunks of steps, laid out [C, M] (chunk first, see _segment_collision):
    chunk_first: tuple[np.ndarray, np.ndarray]  # x, y of the centre at the first step of each chunk
    chunk_last: tuple[np.ndarray, np.ndarray]  # x, y of the centre at the last step of each chunk
    chunk_resid: np.ndarray  # max distance of the chunk's centres from the line first-last

    @classmethod
    def build(cls, xy: np.ndarray, heading: np.ndarray, chunk_steps: int) -> EgoTracks:
        xy, heading = np.ascontiguousarray(xy), np.ascontiguousarray(heading)
        first, last, resid = _chunk_planes(xy, int(chunk_steps))
        return cls(xy=xy, cos=np.cos(heading), sin=np.sin(heading), heading=heading,
                   chunk_first=first, chunk_last=last, chunk_resid=resid)


@dataclass(frozen=True, eq=False)
class EgoFootprints:
    """The ego's box along every valid plan at the evaluated steps (1..T), for the collision rule.

    Plans that share their first steps (a tree's plans below one stage-1 node) are split at step
    ``split``: the ``prefix`` tracks are one per group of plans (``group [N]``) over steps
    ``[0, split)``, the ``suffix`` tracks one per plan over ``[split, T)``; ``split`` minimises
    the number of track steps (0 when the plans share nothing). The collision rule evaluates
    each part once, the suffix knowing the prefix's result.
    """

    xy: np.ndarray  # [N, T, 2] box centres
    heading: np.ndarray  # [N, T]
    half_length: float
    half_width: float
    step_lo: np.ndarray  # [T, 2] bounding box of the centres over the plans, per step
    step_hi: np.ndarray  # [T, 2]
    chunk_steps: int
    split: int
    group: np.ndarray  # [N] prefix track of each plan
    prefix: EgoTracks  # [G, split]
    suffix: EgoTracks  # [N, T - split]

    @classmethod
    def from_traj(cls, traj: np.ndarray, length: float, width: float, chunk_steps: int) -> EgoFootprints:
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
        k = int(chunk_steps)
        return cls(xy=xy, heading=h, half_length=0.5 * float(length),
                   half_width=0.5 * float(width), step_lo=lo, step_hi=hi, chunk_steps=k, split=split,
                   group=group, prefix=EgoTracks.build(xy[reps, :split], h[reps, :split], k),
                   suffix=EgoTracks.build(xy[:, split:], h[:, split:], k))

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
        return 0, np.zeros(N, np.int64)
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


def chunk_lines(xy: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Piecewise-linear summary of tracks ``xy [..., T, 2]`` over chunks of ``k`` steps (the last
    chunk may be shorter): the first and last point of each chunk ``[..., C, 2]`` and the largest
    distance ``[..., C]`` of the chunk's points from the constant-rate interpolation between them."""
    T = xy.shape[-2]
    C = -(-T // k)
    if T == 0:
        z = np.zeros((*xy.shape[:-2], 0))
        return z[..., None].repeat(2, -1), z[..., None].repeat(2, -1), z
    pad = C * k - T
    if pad:
        xy = np.concatenate([xy, np.repeat(xy[..., -1:, :], pad, axis=-2)], axis=-2)
    ch = xy.reshape(*xy.shape[:-2], C, k, 2)
    n = np.minimum(k, T - np.arange(C) * k)  # steps in each chunk
    first = ch[..., 0, :]
    last = ch[..., np.arange(C), n - 1, :]
    frac = np.minimum(np.arange(k)[None, :] / np.maximum(n - 1, 1)[:, None], 1.0)  # [C, k]
    step = last - first
    resid2 = np.zeros(first.shape[:-1])
    for j in range(1, k):  # (the first step is on the line)
        ex = ch[..., j, 0] - (first[..., 0] + frac[:, j] * step[..., 0])
        ey = ch[..., j, 1] - (first[..., 1] + frac[:, j] * step[..., 1])
        resid2 = np.maximum(resid2, ex * ex + ey * ey)
    return first, last, np.sqrt(resid2)


def _chunk_planes(xy: np.ndarray, k: int):
    """:func:`chunk_lines` of tracks ``xy [M, L, 2]`` as contiguous ``[C, M]`` planes:
    ``((first x, first y), (last x, last y), resid)``."""
    first, last, resid = chunk_lines(xy, k)
    t = lambda a: np.ascontiguousarray(a.T)  # noqa: E731
    return (t(first[..., 0]), t(first[..., 1])), (t(last[..., 0]), t(last[..., 1])), t(resid)


def collision_per_agent(ego: EgoFootprints, futures: np.ndarray, sizes: np.ndarray,
                        cfg: RuleConfig, active: np.ndarray | None = None) -> np.ndarray:
    """Collision robustness ``[N, A]`` of every plan against every agent (clipped).

    ``futures [A, T, 3]`` (x, y, heading at the plan steps), ``sizes [A, 2]`` (length, width);
    inactive agents (``active == False``) get ``clip``. The rule's value is the min over agents.
    Each (plan, agent) value is computed independently of the other agents.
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
    # 1. Agents and steps within reach of some plan: bounding circles against the per-step box
    #    of all plans' centres.
    q = futures[..., :2]
    g = np.maximum(np.maximum(ego.step_lo[None] - q, q - ego.step_hi[None]), 0.0)  # [A, T, 2]
    reach = ego_reach + 0.5 * np.hypot(sizes[:, 0], sizes[:, 1])  # [A]
    near = (g[..., 0] ** 2 + g[..., 1] ** 2 < (clip + reach[:, None]) ** 2) & act[:, None]
    agents = np.flatnonzero(near.any(axis=1))
    if len(agents) == 0:
        return out
    fut = futures[agents]
    agent = _Agents(fut, np.cos(fut[..., 2]), np.sin(fut[..., 2]), 0.5 * sizes[agents, 0], 0.5 * sizes[agents, 1],
                    reach[agents], near[agents])
    S, tau = len(agents), ego.split
    # 2. The shared prefix once per group of plans, then each plan's suffix, bounded by the
    #    prefix's value: V = min(prefix, suffix), unless the prefix already has a contact whose
    #    first one is a rear-end contact (then V is the prefix's value before it) or is not
    #    (then the suffix is a plain min, without the first-contact rule).
    inf = np.full((N, S), np.inf)
    if tau > 0:
        v1, c1, r1 = _segment_collision(ego.prefix, ego.half_length, ego.half_width, agent.steps(0, tau),
                                        np.full((len(ego.prefix.xy), S), np.inf),
                                        np.full((len(ego.prefix.xy), S), cfg.ignore_rear_end),
                                        np.ones((len(ego.prefix.xy), S), bool), cfg)
        v1, c1, r1 = v1[ego.group], c1[ego.group], r1[ego.group]
        done = c1 & r1
        bound0, logic = v1, cfg.ignore_rear_end & ~c1
    else:
        v1, done, bound0, logic = inf, np.zeros((N, S), bool), inf, np.full((N, S), cfg.ignore_rear_end)
    if tau < T:
        value, _, _ = _segment_collision(ego.suffix, ego.half_length, ego.half_width, agent.steps(tau, T),
                                         bound0, logic, ~done, cfg)
        value = np.where(done, v1, value)
    else:
        value = v1
    out[:, agents] = np.clip(value, -clip, clip)  # inf (nothing within reach) -> clip
    return out


@dataclass(frozen=True, eq=False)
class _Agents:
    """The agents within reach of some plan, over some steps, as the collision rule uses them."""

    fut: np.ndarray  # [S, L, 3]
    cos: np.ndarray  # [S, L] of the heading
    sin: np.ndarray  # [S, L]
    ql: np.ndarray  # [S] half length
    qw: np.ndarray  # [S] half width
    reach: np.ndarray  # [S] ego's circumradius + agent's
    near: np.ndarray  # [S, L] within reach of some plan at that step

    def steps(self, a: int, b: int) -> _Agents:
        return _Agents(self.fut[:, a:b], self.cos[:, a:b], self.sin[:, a:b], self.ql, self.qw, self.reach,
                       self.near[:, a:b])


def _segment_collision(tr: EgoTracks, hl: float, hw: float, ag: _Agents, bound0: np.ndarray,
                       logic: np.ndarray, todo: np.ndarray,
                       cfg: RuleConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Collision of ego tracks ``tr [M, L]`` and agents ``ag [S, L]`` over the same steps.

    For each (track, agent) pair with ``todo [M, S]``: ``value = min(bound0, v)`` where ``v`` is
    the min over the steps of the box distance or, where ``logic [M, S]`` (the first-contact
    rule applies) and the first contact is a rear-end contact, the min over the steps before it;
    ``bound0`` is the value already reached before these steps. Also returns whether the pair
    has a contact and whether its first contact is a rear-end one (both only where ``logic``
    and a contact is possible). Values of ``clip`` or more are only known to be that large.
    Every pair is computed independently of the others, and only what can change ``value`` is
    evaluated:

    1. per chunk of ``chunk_steps`` steps, the relative motion of the two centres is a line
       segment up to both tracks' residuals, which bounds the box distance over the chunk from
       below and above (circumscribed / inscribed circles); only the chunks that can hold the
       pair's minimum (or, with ``logic`` and a possible contact, its first contact and the
       minimum before it) are kept;
    2. per step of those, the separations along the four edge normals bound the distance from
       below (``lb``, :func:`_gap_lower_bound`);
    3. per pair, the step of smallest ``lb`` gets its exact value (``lb`` itself where that is
       certified exact: overlap, or a face in front of the other box's extreme point; else the
       corner-to-box distances), an upper bound on the pair's minimum; every other step whose
       ``lb`` is not above it gets its exact value too;
    4. under the first-contact rule, a pair's first contact is its first step of ``lb <= 0``
       (overlaps are certified), and it decides which steps count.
    """
    M, L = tr.xy.shape[:2]
    fut = ag.fut
    S = fut.shape[0]
    clip, slack, K = cfg.clip, cfg.prune_slack, int(cfg.chunk_steps)
    value = bound0.copy()
    contact = np.zeros((M, S), bool)
    rear = np.zeros((M, S), bool)
    if M == 0 or S == 0 or L == 0 or not todo.any():
        return value, contact, rear
    ql, qw, reach = ag.ql, ag.qw, ag.reach
    # 1. Chunk bounds, laid out [C, M, S] (chunk first: the reductions over chunks are then
    #    elementwise). Over a chunk the relative position of the two centres is the line between
    #    its values at the chunk's ends, up to both residuals rho, so the centre distance lies in
    #    [distance of that segment from 0 - rho, its farther end + rho].
    (afx, afy), (alx, aly), a_resid = _chunk_planes(fut[..., :2], K)  # [C, S]
    (efx, efy), (elx, ely), e_resid = tr.chunk_first, tr.chunk_last, tr.chunk_resid  # [C, M]
    C = len(afx)
    pad = C * K - L
    near = ag.near
    near_pad = np.concatenate([near, np.zeros((S, pad), bool)], axis=1) if pad else near
    live = np.ascontiguousarray(near_pad.reshape(S, C, K).any(axis=2).T)[:, None, :] & todo[None]  # [C, M, S]
    r0x, r0y = afx[:, None, :] - efx[:, :, None], afy[:, None, :] - efy[:, :, None]
    r1x, r1y = alx[:, None, :] - elx[:, :, None], aly[:, None, :] - ely[:, :, None]
    drx, dry = r1x - r0x, r1y - r0y
    tau = np.minimum(np.maximum(-(r0x * drx + r0y * dry) / np.maximum(drx * drx + dry * dry, 1e-12), 0.0), 1.0)
    cx, cy = r0x + tau * drx, r0y + tau * dry
    rho = e_resid[:, :, None] + a_resid[:, None, :]
    dead = np.where(live, 0.0, np.inf)
    lb_c = np.sqrt(cx * cx + cy * cy) - (rho + reach) + dead
    far = np.sqrt(np.maximum(r0x * r0x + r0y * r0y, r1x * r1x + r1y * r1y))
    ub_c = far + rho - (min(hl, hw) + np.minimum(ql, qw)) + dead
    bound_c = np.minimum(ub_c.min(axis=0), bound0)  # [M, S]
    keep = (lb_c < clip) & (lb_c <= bound_c + slack)
    maybe_c = logic & (lb_c.min(axis=0) <= 0.0)
    if maybe_c.any():  # the first contact and the minimum before it: running bound over chunks
        acc = np.minimum(ub_c[0], bound0)
        for c in range(C):
            acc = np.minimum(acc, ub_c[c])
            keep[c] |= maybe_c & (lb_c[c] < clip) & (lb_c[c] <= acc + slack)
    n_k, s_k, c_k = np.nonzero(keep.transpose(1, 2, 0))  # sorted by (track, agent, chunk)
    if len(n_k) == 0:
        return value, contact, rear
    # 2. Their steps (sorted by track, agent, step), near ones only, and the separating-axis
    #    lower bound of each.
    t_i = (c_k[:, None] * K + np.arange(K)[None]).reshape(-1)
    n_i = np.repeat(n_k, K)
    s_i = np.repeat(s_k, K)
    ok = t_i < L
    ok[ok] = near[s_i[ok], t_i[ok]]
    n_i, s_i, t_i = n_i[ok], s_i[ok], t_i[ok]
    fe = n_i * L + t_i
    fa = s_i * L + t_i
    dx = fut[..., 0].ravel()[fa] - tr.xy[..., 0].ravel()[fe]
    dy = fut[..., 1].ravel()[fa] - tr.xy[..., 1].ravel()[fe]
    rel = _relative(dx, dy, tr.cos.ravel()[fe], tr.sin.ravel()[fe], ag.cos.ravel()[fa], ag.sin.ravel()[fa])
    qli, qwi = ql[s_i], qw[s_i]
    seps = _separations(*rel, hl, hw, qli, qwi)
    lb = _gap_lower_bound(seps)
    values = np.full(len(lb), np.inf)  # exact values where computed (nowhere else can they matter)

    def exact(sel: np.ndarray) -> np.ndarray:
        """Exact values of items ``sel``, stored in ``values``; returns whether certified."""
        r = [x[sel] for x in rel]
        q_l, q_w = qli[sel], qwi[sel]
        sep4 = [x[sel] for x in seps]
        cert = _certified(sep4, *r, hl, hw, q_l, q_w)
        out = sep4[4].copy()
        if not cert.all():
            u = ~cert
            out[u] = _corner_gap(*(x[u] for x in r), hl, hw, q_l[u], q_w[u])
        values[sel] = out
        return cert

    # 3. Per (track, agent) pair: segments of consecutive items.
    pair = n_i * S + s_i
    starts = np.flatnonzero(np.concatenate([[True], pair[1:] != pair[:-1]]))
    seg = np.repeat(np.arange(len(starts)), np.diff(np.append(starts, len(pair))))
    p_n, p_s = n_i[starts], s_i[starts]
    p_b0 = bound0[p_n, p_s]
    min_lb = np.minimum.reduceat(lb, starts)
    # 4. Pairs that may touch, under the first-contact rule. A contact is exactly a step with
    #    lb <= 0 (the separating-axis value is exact for overlaps), so the first one is the
    #    pair's first such item (every chunk that can hold it was kept). If it is a rear-end
    #    contact, the value is the min over the steps before it (below, as for any pair);
    #    otherwise it is the min over all steps, which is <= 0 and so the smallest lb.
    maybe = (min_lb <= 0.0) & logic[p_n, p_s]
    plain = ~maybe
    touching = np.zeros(len(starts), bool)  # contact, not from behind: the deepest overlap
    if maybe.any():
        touch = np.flatnonzero((lb <= 0.0) & maybe[seg])
        touch = touch[np.concatenate([[True], seg[touch][1:] != seg[touch][:-1]])]  # first per pair
        n_c, s_c, t_c = n_i[touch], s_i[touch], t_i[touch]
        is_rear = _is_rear_end(tr.xy[n_c, t_c], tr.cos[n_c, t_c], tr.sin[n_c, t_c], tr.heading[n_c, t_c],
                               hl, fut[s_c, t_c], cfg.rear_end_max_heading_diff)
        contact[n_c, s_c] = True
        rear[n_c, s_c] = is_rear
        hit = seg[touch]
        plain[hit[is_rear]] = True
        cut = np.full(len(starts), len(lb))
        cut[hit[is_rear]] = touch[is_rear]
        lb = np.where(np.arange(len(lb)) < cut[seg], lb, np.inf)  # rear-end pairs: steps before it
        touching = maybe & ~plain
        min_lb = np.where(touching, min_lb, np.minimum.reduceat(lb, starts))
    # 5. The plain minimum: the step of smallest lb exactly (an upper bound on the pair's
    #    minimum, usually it), then every other step whose lb is not above that bound.
    plain &= min_lb < np.minimum(p_b0 + slack, clip)
    at_min = np.flatnonzero((lb == min_lb[seg]) & plain[seg])
    first = at_min[np.concatenate([[True], seg[at_min][1:] != seg[at_min][:-1]])] if len(at_min) else at_min
    exact(first)
    bound = np.minimum(p_b0, clip)
    bound[seg[first]] = np.minimum(bound[seg[first]], values[first])
    sel = np.flatnonzero(plain[seg] & (lb <= bound[seg] + slack) & ~np.isfinite(values))
    if len(sel):
        exact(sel)
    v = np.minimum(np.minimum.reduceat(values, starts), p_b0)
    v[touching] = np.minimum(min_lb[touching], p_b0[touching])
    value[p_n, p_s] = v
    return value, contact, rear


def _is_rear_end(p: np.ndarray, c: np.ndarray, s: np.ndarray, heading: np.ndarray, hl: float,
                 agent: np.ndarray, max_heading_diff: float) -> np.ndarray:
    """Whether the agent (``[M, 3]`` x, y, heading) is behind the ego's rear edge, heading the
    same way (within ``max_heading_diff``), at the given ego poses."""
    u = c * (agent[:, 0] - p[:, 0]) + s * (agent[:, 1] - p[:, 1])
    same_way = np.abs(wrap_angle(agent[:, 2] - heading)) < max_heading_diff
    return (u < -hl) & same_way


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
    unsplit: tuple[np.ndarray, np.ndarray, np.ndarray]  # (poly, cum, vertex_heading) before the split

    @classmethod
    def build(cls, m: MapData, route: np.ndarray, cfg: RuleConfig) -> RouteFrame:
        route = np.asarray(route, np.int64)
        if len(route) == 0:
            raise ValueError("the scene's route is empty: the route rules need at least one lane")
        parts, first_idx, last_idx, n = [], [], [], 0
        for lane in route:
            p = np.asarray(m.lane(int(lane)))
            if parts and np.linalg.norm(parts[-1][-1] - p[0]) < 1e-6:
                p = p[1:]
                first_idx.append(n - 1)
            else:
                first_idx.append(n)
            parts.append(p)
            n += len(p)
            last_idx.append(n - 1)
        core = np.concatenate(parts, axis=0)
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
        unsplit = (poly, cum, vh)
        poly, cum, vh = _split_segments(poly, cum, vh, cfg.route_vertex_spacing)
        return cls(poly=poly, cum=cum, vertex_heading=vh, lanes=route,
                   lane_start_s=cum_core[first_idx], lane_end_s=cum_core[last_idx],
                   speed_limit=np.asarray(m.lane_speed_limit)[route],
                   index=PolylineIndex(poly, k=int(cfg.projection_neighbours)),
                   seg_ds=np.diff(cum), seg_dheading=wrap_angle(np.diff(vh)), unsplit=unsplit)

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

    def lane_position(self, s: np.ndarray) -> np.ndarray:
        """Index into the route of the lane at arc length ``s`` (first/last lane beyond the ends)."""
        k = np.searchsorted(self.lane_start_s, s, side="right") - 1
        return np.clip(k, 0, len(self.lanes) - 1)


def _split_segments(poly: np.ndarray, cum: np.ndarray, heading: np.ndarray,
                    spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split every segment longer than ``spacing`` into equal parts. The new vertices lie on the
    segments, their arc length and tangent heading are interpolated linearly (heading across the
    shorter way round), so the polyline's points, arc length and interpolated route heading are
    unchanged; the evenly short segments let the certified projection
    (:class:`~sparq.scene.geometry.PolylineIndex`) almost never fall back to brute force."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    parts = np.maximum(np.ceil(seg / spacing - 1e-9), 1).astype(np.int64)
    if np.all(parts == 1):
        return poly, cum, heading
    seg_of = np.repeat(np.arange(len(seg)), parts)
    frac = (np.arange(int(parts.sum())) - np.repeat(np.cumsum(parts) - parts, parts)) / parts[seg_of]
    a, b = seg_of, seg_of + 1
    new_poly = poly[a] + frac[:, None] * (poly[b] - poly[a])
    new_cum = cum[a] + frac * (cum[b] - cum[a])
    new_heading = wrap_angle(heading[a] + wrap_angle(heading[b] - heading[a]) * frac)
    start = frac == 0.0  # the original vertices keep their exact values
    new_poly[start], new_cum[start], new_heading[start] = poly[a[start]], cum[a[start]], heading[a[start]]
    return (np.concatenate([new_poly, poly[-1:]]), np.concatenate([new_cum, cum[-1:]]),
            np.concatenate([new_heading, heading[-1:]]))


_ROUTES: weakref.WeakKeyDictionary[MapData, dict] = weakref.WeakKeyDictionary()
_AREAS: weakref.WeakKeyDictionary[MapData, list] = weakref.WeakKeyDictionary()


def route_frame(scene: Scene, cfg: RuleConfig) -> RouteFrame:
    """The memoised :class:`RouteFrame` of the scene's route on its map."""
    per_map = _ROUTES.setdefault(scene.map, {})
    key = (tuple(int(r) for r in scene.route), cfg.route_extension, cfg.route_extension_spacing,
           cfg.route_vertex_spacing, int(cfg.projection_neighbours))
    rf = per_map.get(key)
    if rf is None:
        rf = per_map[key] = RouteFrame.build(scene.map, scene.route, cfg)
    return rf


def footprint_corners(xy: np.ndarray, heading: np.ndarray, length: float, width: float) -> np.ndarray:
    """``[..., 4, 2]`` corners of boxes with centres ``xy [..., 2]`` and headings ``[...]``."""
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    lx = 0.5 * length * np.array([1.0, 1.0, -1.0, -1.0])
    ly = 0.5 * width * np.array([1.0, -1.0, -1.0, 1.0])
    return np.stack([xy[..., 0:1] + c * lx - s * ly, xy[..., 1:2] + s * lx + c * ly], axis=-1)


def _corner_planes(xy: np.ndarray, heading: np.ndarray, length: float,
                   width: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`footprint_corners` of centres ``xy [M, 2]`` as coordinate planes ``x, y [4, M]``."""
    c, s = np.cos(heading), np.sin(heading)
    lx = (0.5 * length * np.array([1.0, 1.0, -1.0, -1.0]))[:, None]
    ly = (0.5 * width * np.array([1.0, -1.0, -1.0, 1.0]))[:, None]
    return xy[:, 0] + (c * lx - s * ly), xy[:, 1] + (s * lx + c * ly)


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
        if (area.resolution == cfg.raster_resolution and area.clip == cfg.clip
                and np.all(area.lo <= lo) and np.all(area.hi >= hi)):
            return area
    area = DrivableArea.covering(m, lo, hi, resolution=cfg.raster_resolution, clip=cfg.clip)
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
        N, T1 = traj.shape[:2]
        T = T1 - 1
        clip = cfg.clip
        length, width = float(scene.ego[-1, LENGTH]), float(scene.ego[-1, WIDTH])
        rf = route_frame(scene, cfg)
        rho = np.full((N, len(MAP_RULE_NAMES)), clip)
        if N == 0:
            area = drivable if drivable is not None else DrivableArea(scene.map, radius=1.0, clip=clip)
            return cls(rho, area, rf)
        area = drivable if drivable is not None else drivable_area_for(scene.map, traj, length, width, cfg)
        # Every per-step term is computed once per distinct state (plans share their prefixes,
        # see distinct_states) and gathered back for the min over steps.
        new, index = distinct_states(traj)
        states = traj[new]
        xy, heading, speed = states[:, PX:PY + 1], states[:, PHEADING], states[:, PSPEED]
        s, d, rh = rf.project(xy)  # route projection of the centres
        limit = rf.speed_limit[rf.lane_position(s)]
        terms = np.empty((4, len(states)))
        terms[0] = area.margin_xy(*_corner_planes(xy, heading, length, width)).min(axis=0)  # offroad
        terms[1] = limit + cfg.speed_tolerance - speed  # speed limit
        terms[2] = cfg.centerline_tolerance - np.abs(d)  # route centerline distance
        herr = np.abs(wrap_angle(heading - rh))
        terms[3] = np.where(speed > cfg.alignment_min_speed, cfg.alignment_tolerance - herr, np.inf)
        worst = np.take(terms, index[:, 1:], axis=1).min(axis=2)  # [4, N] over the steps 1..T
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
    last = H - 1 - np.argmax(valid[:, ::-1], axis=1)
    st = ag[np.arange(A), last]
    return st[:, [LENGTH, WIDTH]], valid.any(axis=1)


def rule_robustness(scene: Scene, plans: Plans | np.ndarray, futures: np.ndarray,
                    cfg: RuleConfig) -> np.ndarray:
    """``[N, 7]`` robustness of plans (a :class:`Plans` or a ``[N, T+1, 6]`` array, all rows
    evaluated) against the agents' predicted ``futures [A, T, 3]``."""
    traj = plans.traj if isinstance(plans, Plans) else np.asarray(plans, dtype=np.float64)
    ego = EgoFootprints.from_traj(traj, scene.ego[-1, LENGTH], scene.ego[-1, WIDTH], cfg.chunk_steps)
    sizes, active = agent_sizes(scene)
    col = collision_per_agent(ego, futures, sizes, cfg, active)
    out = np.empty((traj.shape[0], NUM_RULES))
    out[:, COLLISION] = col.min(axis=1, initial=cfg.clip)
    out[:, 1:] = MapRules.compute(scene, traj, cfg).robustness
    return out


__all__ = [
    "RULE_NAMES", "NUM_RULES", "MAP_RULE_NAMES", "COLLISION", "OFFROAD", "TRAFFIC_LIGHT",
    "SPEED_LIMIT", "PROGRESSION", "ROUTE_CENTERLINE_DISTANCE", "ROUTE_ALIGNMENT", "RuleConfig",
    "EgoFootprints", "EgoTracks", "MapRules", "RouteFrame", "box_signed_distance", "collision_per_agent",
    "route_frame", "drivable_area_for", "distinct_states", "footprint_corners", "front_arc_length", "red_route_lights",
    "agent_sizes", "chunk_lines",
    "rule_robustness",
]
