"""Longitudinal traffic simulation: the intelligent driver model, vectorised over agents.

Every IDM body moves along its own path (a lane sequence). Its leader is the nearest body ahead
on a shared stretch of lane, found for all pairs at once from each body's lane table:

- ``j`` is on a lane of ``i``'s path: the gap is the path distance from ``i`` to ``j``;
- ``j`` has not yet reached the first lane the two paths share (a merge, or two connectors
  joining one exit): the gap is the difference of their distances to that lane, so the body
  nearer the merge point leads (zipper merging);
- a lane-changing ``j`` also occupies its origin lane until its manoeuvre is half done.

Stop lines whose light is red (or yellow, when the body can still stop comfortably) and
crossings occupied by pedestrians act as standing leaders. In curves the desired speed follows
``sqrt(a_lat / curvature)``; before a curve a body brakes at the constant deceleration that
brings it to that speed at the curve's start. Above its
desired speed a body brakes with at most the comfortable deceleration (the "improved IDM" free
term), so speed limits never cause emergency braking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sparq.scene.model import LIGHT_GREEN, LIGHT_YELLOW
from sparq.scenes.synthetic.config import IDMConfig
from sparq.scenes.synthetic.idm_kernel import BLOCKED, IDMArrays, IDMParams, idm_step


@dataclass
class IDMBodies:
    """IDM-driven bodies, arrays over bodies ``[M]`` unless noted."""

    s: np.ndarray  # initial arc length along the path
    v: np.ndarray  # initial speed
    v_des: np.ndarray  # desired speed
    max_accel: np.ndarray
    headway: np.ndarray  # time headway T
    half_length: np.ndarray
    parked: np.ndarray  # bool, never moves
    lanes: np.ndarray  # [M, K] lane sequence of each path, -1 padded
    lane_start: np.ndarray  # [M, K+1] arc length where each lane starts, +inf padded
    lane2: np.ndarray  # lane a lane changer still occupies (its origin lane), -1 none
    lane2_until: np.ndarray  # arc length up to which it occupies lane2
    event_s: np.ndarray  # [M, E] arc length of stop positions (stop lines, crossings), +inf padded
    event_row: np.ndarray  # [M, E] row of the state table that says whether the stop applies


@dataclass
class IDMState:
    """Arc lengths, speeds and yellow-light decisions of the bodies at one moment ``[M]``."""

    s: np.ndarray
    v: np.ndarray
    committed: np.ndarray  # [M, E] decided to stop at that (yellow) stop


class IDMSimulation:
    """Steps :class:`IDMBodies` forward; ``run`` returns arc lengths and speeds per step.

    Interactions are evaluated only for pairs of bodies whose paths share a lane (or whose
    path meets a lane changer's origin lane), as flat pair arrays sorted by follower.
    """

    def __init__(self, bodies: IDMBodies, num_lanes: int, lane_curve_speed: np.ndarray,
                 cfg: IDMConfig, dt: float) -> None:
        self.b = bodies
        self.cfg = cfg
        self.dt = dt
        M, K = bodies.lanes.shape
        self.M = M
        self.rows = np.arange(M)
        valid = bodies.lanes >= 0
        # start_tab[i, l]: arc length on i's path where lane l starts (nan when l is not on it).
        start_tab = np.full((M, num_lanes + 1), np.nan)  # last column: "no lane"
        ii = np.repeat(self.rows, K).reshape(M, K)
        start_tab[ii[valid], bodies.lanes[valid]] = bodies.lane_start[:, :K][valid]
        self.start_tab = start_tab
        # First lane of i's path that is also on j's path (walking i's lanes in order).
        on_path = np.isfinite(start_tab)  # [M, L+1]
        first = np.full((M, M), -1, np.int64)
        for k in range(K):
            lane_k = np.where(valid[:, k], bodies.lanes[:, k], num_lanes)
            shared = on_path[:, lane_k].T & (first < 0)  # [i, j]: j's path holds i's k-th lane
            first[shared] = np.broadcast_to(lane_k[:, None], (M, M))[shared]
        np.fill_diagonal(first, -1)
        lane2 = np.where(bodies.lane2 >= 0, bodies.lane2, num_lanes)
        meets_lane2 = on_path[:, lane2] & (bodies.lane2 >= 0)[None, :]
        np.fill_diagonal(meets_lane2, False)
        pi, pj = np.nonzero((first >= 0) | meets_lane2)
        # One dummy self-pair per body keeps every reduceat segment non-empty.
        pi, pj = np.concatenate([pi, self.rows]), np.concatenate([pj, self.rows])
        order = np.lexsort((pj, pi))
        self.pi, self.pj = pi[order], pj[order]
        self.dummy = self.pi == self.pj
        self.seg = np.searchsorted(self.pi, self.rows)
        fc = np.where(self.dummy, num_lanes, first[self.pi, self.pj])
        fc = np.where(fc < 0, num_lanes, fc)
        si, sj = start_tab[self.pi, fc], start_tab[self.pj, fc]
        # Merging pairs: j's path reaches the first shared lane from another lane than i's.
        self.merge = np.flatnonzero(np.isfinite(sj) & (sj > 0) & (si > 0) & ~self.dummy)
        self.merge_offset = (si - sj)[self.merge]
        self.merge_start_j = sj[self.merge]
        self.pair_lane2 = lane2[self.pj]
        self.pair_live = ~self.dummy
        self.half_sum = bodies.half_length[self.pi] + bodies.half_length[self.pj]
        self.lane_change = bool(np.any(bodies.lane2 >= 0))
        vc = np.append(lane_curve_speed, np.inf)  # index -1 (padding) -> no curve
        self.curve_speed = vc[np.concatenate([bodies.lanes, np.full((M, 1), -1)], axis=1)]
        self.sqrt_ab = np.sqrt(bodies.max_accel * cfg.comfort_decel)
        self.pair_headway = bodies.headway[self.pi]
        self.pair_inv_2sqrt_ab = 1.0 / (2 * self.sqrt_ab[self.pi])
        self.has_events = bool(np.isfinite(bodies.event_s).any())
        self.has_curves = bool(np.isfinite(self.curve_speed).any())
        P = len(self.pi)
        is_merge = np.zeros(P, bool)
        is_merge[self.merge] = True
        merge_offset, merge_start_j = np.zeros(P), np.zeros(P)
        merge_offset[self.merge], merge_start_j[self.merge] = self.merge_offset, self.merge_start_j

        def f64(a):
            return np.ascontiguousarray(a, dtype=np.float64)

        def i64(a):
            return np.ascontiguousarray(a, dtype=np.int64)

        self.arrays = IDMArrays(
            np.ascontiguousarray(bodies.parked, dtype=bool), f64(bodies.v_des), f64(bodies.max_accel),
            f64(bodies.headway), f64(bodies.half_length), i64(bodies.lanes), f64(bodies.lane_start),
            i64(bodies.lane2), f64(bodies.lane2_until), f64(bodies.event_s), i64(bodies.event_row),
            f64(start_tab), f64(self.curve_speed), f64(self.sqrt_ab), i64(self.pi), i64(self.pj), i64(self.seg),
            is_merge, merge_offset, merge_start_j, i64(self.pair_lane2), np.ascontiguousarray(self.pair_live, dtype=bool),
            f64(self.half_sum), f64(self.pair_headway), f64(self.pair_inv_2sqrt_ab))
        self.params = IDMParams(float(cfg.min_gap), float(cfg.comfort_decel), float(cfg.max_decel), float(cfg.exponent),
                                float(cfg.yellow_decel), float(cfg.stop_overshoot), self.has_events, self.has_curves,
                                self.lane_change)

    def pair_gaps(self, s: np.ndarray, k: np.ndarray, lane: np.ndarray) -> np.ndarray:
        """Bumper gap of each pair ``(i, j)`` with ``j`` ahead of ``i`` (nan when ``j`` is not
        ``i``'s potential leader)."""
        b, pi, pj = self.b, self.pi, self.pj
        slocal = s - b.lane_start[self.rows, k]
        ds = s[pj] - s[pi]
        g = self.start_tab[pi, lane[pj]] + (slocal[pj] - s[pi])
        if len(self.merge):
            m = self.merge
            approaching = s[pj[m]] < self.merge_start_j
            g[m] = np.fmin(g[m], np.where(approaching, self.merge_offset + ds[m], np.nan))
        if self.lane_change:
            occ = (b.lane2 >= 0) & (s < b.lane2_until)
            if occ.any():
                g2 = self.start_tab[pi, self.pair_lane2] + ds
                g = np.fmin(g, np.where(occ[pj], g2, np.nan))
        return np.where((g > 0) & self.pair_live, g - self.half_sum, np.inf)

    def interaction(self, s: np.ndarray, v: np.ndarray, k: np.ndarray, lane: np.ndarray) -> np.ndarray:
        """IDM interaction term ``max_j (s*(v_i, v_i - v_j) / gap_ij)^2`` of each body."""
        gap = self.pair_gaps(s, k, lane)
        vi = v[self.pi]
        s_star = self.cfg.min_gap + np.maximum(
            0.0, vi * (self.pair_headway + (vi - v[self.pj]) * self.pair_inv_2sqrt_ab))
        z = s_star / np.maximum(gap, 0.1)
        return np.maximum.reduceat(z * z, self.seg)

    def safe_speeds(self, s: np.ndarray, v: np.ndarray, k: np.ndarray, lane: np.ndarray) -> np.ndarray:
        """Largest speed of each body from which it can stop comfortably behind its leaders and
        keep its time headway (inf without leaders)."""
        c = self.cfg
        gap = self.pair_gaps(s, k, lane)
        room = np.maximum(gap - c.min_gap, 0.0)
        vj = v[self.pj]
        safe = np.minimum(np.sqrt(vj * vj + 2 * c.comfort_decel * room), room / self.pair_headway + vj)
        return np.minimum.reduceat(safe, self.seg)

    def stop_gaps(self, states: np.ndarray, s: np.ndarray, v: np.ndarray,
                  committed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bumper gap to the nearest stop that applies under the event rows' ``states [R]`` (red
        light, yellow light the body has decided to stop at, occupied crossing), and the updated
        yellow decisions."""
        b, c = self.b, self.cfg
        st = states[b.event_row]
        egap = b.event_s - (s + b.half_length)[:, None]
        yellow = st == LIGHT_YELLOW
        committed = (committed | (yellow & (egap > (v * v / (2 * c.yellow_decel))[:, None]))) & (st != LIGHT_GREEN)
        blocked = (egap > -c.stop_overshoot) & ((st == BLOCKED) | (yellow & committed))
        return np.where(blocked, egap, np.inf).min(axis=1), committed

    def run(self, states: np.ndarray, dts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Simulate steps of lengths ``dts [T]``; ``states [R, T]`` holds the light/crossing
        state of each event row per step. Returns arc lengths and speeds ``[M, T + 1]`` and the
        (constant) acceleration of each step ``[M, T]`` (zero while standing)."""
        steps = len(dts)
        st = self.start()
        S, V = np.empty((self.M, steps + 1)), np.empty((self.M, steps + 1))
        A = np.empty((self.M, steps))
        S[:, 0], V[:, 0] = st.s, st.v
        for t, dt in enumerate(dts):
            A[:, t] = self.step(st, states[:, t], dt)
            S[:, t + 1], V[:, t + 1] = st.s, st.v
        return S, V, A

    def start(self, s: np.ndarray | None = None, v: np.ndarray | None = None) -> IDMState:
        """The state to :meth:`step` from: the bodies' initial arc lengths and speeds, or the
        given ones (e.g. the end of a warm-up)."""
        b = self.b
        s = b.s if s is None else s
        v = b.v if v is None else v
        return IDMState(s=np.asarray(s, np.float64).copy(), v=np.asarray(v, np.float64).copy(),
                        committed=np.zeros(b.event_s.shape, bool))

    def step(self, st: IDMState, states: np.ndarray, dt: float) -> np.ndarray:
        """Advance ``st`` in place by one step of length ``dt``; ``states [R]`` is the
        light/crossing state of each event row during the step. Returns the step's (constant)
        acceleration of each body. A caller may overwrite ``st.s`` and ``st.v`` of a body
        between steps (a body driven from outside, e.g. the ego in closed loop): the others
        react to it as to any leader. Compiled (:func:`~sparq.scenes.synthetic.idm_kernel.idm_step`):
        the same values as :meth:`step_reference`, to the bit."""
        a, st.s, st.v, committed = idm_step(self.arrays, self.params, np.ascontiguousarray(st.s, dtype=np.float64),
                                            np.ascontiguousarray(st.v, dtype=np.float64), st.committed,
                                            np.ascontiguousarray(states), float(dt))
        if self.has_events:
            st.committed = committed
        return a

    def step_reference(self, st: IDMState, states: np.ndarray, dt: float) -> np.ndarray:
        """:meth:`step` vectorised over bodies and pairs in numpy: the definition the compiled
        step is tested against."""
        b, c = self.b, self.cfg
        s, v = st.s, st.v
        moving = ~b.parked
        v_des = np.maximum(b.v_des, 0.1)
        gap_e = np.full(self.M, np.inf)
        rows = self.rows
        k = np.sum(s[:, None] >= b.lane_start, axis=1) - 1
        lane = b.lanes[rows, k]
        z_v = self.interaction(s, v, k, lane)
        if self.has_events:
            gap_e, st.committed = self.stop_gaps(states, s, v, st.committed)
        # Desired speed: the limit and the current curve; the next curve is reached at its
        # comfortable speed by braking at the constant deceleration that just suffices.
        if self.has_curves:
            v0 = np.maximum(np.minimum(v_des, self.curve_speed[rows, k]), 0.1)
            a = self.acceleration(v, v0, z_v, gap_e)
            vc = np.minimum(self.curve_speed[rows, k + 1], 1e3)
            dist_next = np.clip(b.lane_start[rows, k + 1] - s, 0.5, 1e6)
            a = np.where(v > vc, np.maximum(np.minimum(a, (vc * vc - v * v) / (2 * dist_next)), -c.max_decel), a)
        else:
            a = self.acceleration(v, v_des, z_v, gap_e)
        a = a * moving
        v_new = v + a * dt
        ds = np.where(v_new < 0, v * v / (2 * np.maximum(-a, 1e-9)), 0.5 * (v + v_new) * dt)
        st.v = np.maximum(v_new, 0.0)
        st.s = s + ds
        return a

    def acceleration(self, v: np.ndarray, v0: np.ndarray, z_v: np.ndarray, gap_e: np.ndarray) -> np.ndarray:
        """IDM acceleration from the free-road term, the leaders' interaction term ``z_v`` and
        a standing stop at bumper gap ``gap_e``."""
        b, c = self.b, self.cfg
        ratio = v / v0
        free = np.where(ratio <= 1.0, b.max_accel * (1.0 - ratio ** c.exponent),
                        -c.comfort_decel * (1.0 - (1.0 / np.maximum(ratio, 1e-9)) ** c.exponent))
        s_e = c.min_gap + v * b.headway + v * v / (2 * self.sqrt_ab)
        z = np.maximum(z_v, (s_e / np.maximum(gap_e, 0.1)) ** 2)
        return np.clip(free - b.max_accel * z, -c.max_decel, b.max_accel)
