"""One compiled IDM step (the fast path of :meth:`sparq.scenes.synthetic.idm.IDMSimulation.step`).

The same formulas as the vectorised :meth:`~sparq.scenes.synthetic.idm.IDMSimulation.step_reference`,
one body and one pair at a time and in the same order of floating-point operations, so both give
the same arc lengths and speeds to the bit: a scene simulated with either is the same scene.
A step of ~20 bodies is a few dozen small numpy calls; here it is one call.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from sparq.scene.model import LIGHT_GREEN, LIGHT_RED, LIGHT_YELLOW

BLOCKED = LIGHT_RED  # state-table value of an occupied crossing


class IDMArrays(NamedTuple):
    """The bodies and their pair tables as :meth:`IDMSimulation.__init__` builds them."""

    parked: np.ndarray  # [M] bool
    v_des: np.ndarray  # [M]
    max_accel: np.ndarray  # [M]
    headway: np.ndarray  # [M]
    half_length: np.ndarray  # [M]
    lanes: np.ndarray  # [M, K]
    lane_start: np.ndarray  # [M, K + 1]
    lane2: np.ndarray  # [M]
    lane2_until: np.ndarray  # [M]
    event_s: np.ndarray  # [M, E]
    event_row: np.ndarray  # [M, E]
    start_tab: np.ndarray  # [M, L + 1]
    curve_speed: np.ndarray  # [M, K + 1]
    sqrt_ab: np.ndarray  # [M]
    pi: np.ndarray  # [P] follower of each pair, sorted
    pj: np.ndarray  # [P] potential leader
    seg: np.ndarray  # [M] first pair of each follower
    is_merge: np.ndarray  # [P] bool
    merge_offset: np.ndarray  # [P] (0 where not a merge)
    merge_start_j: np.ndarray  # [P]
    pair_lane2: np.ndarray  # [P]
    pair_live: np.ndarray  # [P] bool
    half_sum: np.ndarray  # [P]
    pair_headway: np.ndarray  # [P]
    pair_inv_2sqrt_ab: np.ndarray  # [P]


class IDMParams(NamedTuple):
    """The IDM settings a step reads (``conf/generator/synthetic.yaml`` ``idm``) and which parts apply."""

    min_gap: float
    comfort_decel: float
    max_decel: float
    exponent: float
    yellow_decel: float
    stop_overshoot: float
    has_events: bool
    has_curves: bool
    lane_change: bool


@njit(cache=True, inline="always")
def _at(n: int, i: int) -> int:
    """numpy's index ``i`` into an axis of length ``n`` (negative from the end)."""
    return i + n if i < 0 else i


@njit(cache=True, inline="always")
def _fmin(a: float, b: float) -> float:
    """``np.fmin``: the smaller, ignoring a nan."""
    if math.isnan(a):
        return b
    if math.isnan(b):
        return a
    return a if a <= b else b


@njit(cache=True, inline="always")
def _acceleration(v: float, v0: float, z_v: float, gap_e: float, max_accel: float, headway: float,
                  sqrt_ab: float, p: IDMParams) -> float:
    ratio = v / v0
    if ratio <= 1.0:
        free = max_accel * (1.0 - ratio ** p.exponent)
    else:
        free = -p.comfort_decel * (1.0 - (1.0 / max(ratio, 1e-9)) ** p.exponent)
    s_e = p.min_gap + v * headway + v * v / (2 * sqrt_ab)
    q = s_e / max(gap_e, 0.1)
    z = max(z_v, q * q)
    return min(max(free - max_accel * z, -p.max_decel), max_accel)


@njit(cache=True)
def idm_step(b: IDMArrays, p: IDMParams, s: np.ndarray, v: np.ndarray, committed: np.ndarray,
             states: np.ndarray, dt: float):
    """One step of length ``dt`` from arc lengths ``s`` and speeds ``v`` ``[M]`` under the
    light/crossing ``states [R]``: ``(acceleration, new s, new v, new committed)``."""
    M, K = b.lanes.shape
    K1, L1 = b.lane_start.shape[1], b.start_tab.shape[1]
    k = np.empty(M, np.int64)
    lane = np.empty(M, np.int64)
    slocal = np.empty(M)
    for i in range(M):
        n = 0
        for c in range(K1):
            if s[i] >= b.lane_start[i, c]:
                n += 1
        k[i] = n - 1
        if k[i] >= K:
            raise IndexError("idm_step: a body is past the last lane of its path")
        lane[i] = b.lanes[i, _at(K, k[i])]
        slocal[i] = s[i] - b.lane_start[i, _at(K1, k[i])]
    occ = np.zeros(M, np.bool_)
    if p.lane_change:
        for j in range(M):
            occ[j] = b.lane2[j] >= 0 and s[j] < b.lane2_until[j]
    # the leaders' interaction term, the max over each follower's pairs
    z_v = np.full(M, -math.inf)
    for q in range(b.pi.shape[0]):
        i, j = b.pi[q], b.pj[q]
        ds = s[j] - s[i]
        g = b.start_tab[i, _at(L1, lane[j])] + (slocal[j] - s[i])
        if b.is_merge[q]:
            g = _fmin(g, b.merge_offset[q] + ds if s[j] < b.merge_start_j[q] else math.nan)
        if p.lane_change:
            g = _fmin(g, b.start_tab[i, b.pair_lane2[q]] + ds if occ[j] else math.nan)
        gap = g - b.half_sum[q] if (g > 0 and b.pair_live[q]) else math.inf
        vi = v[i]
        s_star = p.min_gap + max(0.0, vi * (b.pair_headway[q] + (vi - v[j]) * b.pair_inv_2sqrt_ab[q]))
        zq = s_star / max(gap, 0.1)
        zz = zq * zq
        if zz > z_v[i] or math.isnan(zz):
            z_v[i] = zz
    new_committed = committed.copy()
    acc = np.empty(M)
    s_new, v_new = np.empty(M), np.empty(M)
    E, R = b.event_s.shape[1], states.shape[0]
    for i in range(M):
        gap_e = math.inf
        if p.has_events:
            reach = s[i] + b.half_length[i]
            stop_v = v[i] * v[i] / (2 * p.yellow_decel)
            for e in range(E):
                st = states[_at(R, b.event_row[i, e])]
                egap = b.event_s[i, e] - reach
                yellow = st == LIGHT_YELLOW
                com = (committed[i, e] or (yellow and egap > stop_v)) and st != LIGHT_GREEN
                new_committed[i, e] = com
                if egap > -p.stop_overshoot and (st == BLOCKED or (yellow and com)) and egap < gap_e:
                    gap_e = egap
        v_des = max(b.v_des[i], 0.1)
        vi = v[i]
        ki = k[i]
        if p.has_curves:
            v0 = max(min(v_des, b.curve_speed[i, _at(K1, ki)]), 0.1)
            a = _acceleration(vi, v0, z_v[i], gap_e, b.max_accel[i], b.headway[i], b.sqrt_ab[i], p)
            vc = min(b.curve_speed[i, _at(K1, ki + 1)], 1e3)
            dist_next = min(max(b.lane_start[i, _at(K1, ki + 1)] - s[i], 0.5), 1e6)
            if vi > vc:
                a = max(min(a, (vc * vc - vi * vi) / (2 * dist_next)), -p.max_decel)
        else:
            a = _acceleration(vi, v_des, z_v[i], gap_e, b.max_accel[i], b.headway[i], b.sqrt_ab[i], p)
        a = a * (0.0 if b.parked[i] else 1.0)
        vn = vi + a * dt
        if vn < 0:
            ds = vi * vi / (2 * max(-a, 1e-9))
        else:
            ds = 0.5 * (vi + vn) * dt
        acc[i] = a
        v_new[i] = max(vn, 0.0)
        s_new[i] = s[i] + ds
    return acc, s_new, v_new, new_committed
