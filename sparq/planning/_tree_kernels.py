"""Compiled loops of the trajectory tree (:mod:`sparq.planning.tree`).

The tree's arrays are small (tens to hundreds of edges of 26 samples, 92 candidates per node),
so the vectorised numpy version spent most of its time in the fixed cost of many small array
operations. These kernels do the same arithmetic one element at a time, in the same order and
with the same operations, so that their results are bit-identical to the vectorised
definitions. Two things deliberately stay in numpy, outside the kernels:

- the matrix products that evaluate the Hermite polynomials (BLAS uses fused multiply-adds,
  which a plain loop does not reproduce);
- ``arctan2`` (numpy's vectorised version may differ from the C library's in the last bit).

The kernels therefore return the operands of those calls and :mod:`sparq.planning.tree`
finishes the job. Sorting and searching are short hand-written loops (insertion sort,
bisection) rather than numpy's ``sort``/``argsort``/``searchsorted``, which take seconds to
compile; the arrays are a few dozen entries long. The test suite checks every kernel against
the numpy definition it replaces.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from sparq.planning.plans import PACCEL as _PACCEL, PCURVATURE as _PCURVATURE
from sparq.planning.plans import PSPEED as _PSPEED, PX as _PX, PY as _PY
from sparq.scene.kernels import wrap_angle_at

# What a tree edge does (module-level integers are compile-time constants in the kernels), and
# which lane of a node (current / left / right) a lane target follows.
KIND_PADDING, KIND_LANE, KIND_CONSTANT_SPEED, KIND_COMFORT_STOP = -1, 0, 1, 2
SLOT_NONE, SLOT_CURRENT, SLOT_LEFT, SLOT_RIGHT = -1, 0, 1, 2


class EdgeLimits(NamedTuple):
    """The stage duration ``tau`` and the limits an edge must keep (``conf/planner/tree.yaml``;
    built by :meth:`sparq.planning.tree.TreeConfig.edge_limits`)."""

    tau: float
    min_speed: float
    max_lon: float
    max_lat: float
    kmax: float
    curvature_min_speed: float
    curvature_min_speed_sq: float
    heading_tol: float


class CandidateLayout(NamedTuple):
    """Lane slot, acceleration index and offset index of each lane terminal, and the lateral
    offsets and accelerations they index (built by :func:`sparq.planning.tree._candidate_layout`)."""

    slot_of: np.ndarray
    accel_of: np.ndarray
    offset_of: np.ndarray
    offsets: np.ndarray
    accels: np.ndarray


class ChainArrays(NamedTuple):
    """Lane chains laid end to end (built by :meth:`sparq.planning.lanegraph.ChainBatch.arrays`):
    vertices, unit segment directions, vertex tangents and global arc lengths; each chain's first
    and last vertex, length and arc-length shift; each chain lane's start arc length and id, and
    each chain's first and last lane entry."""

    xy: np.ndarray
    seg_dir: np.ndarray
    vertex_tangent: np.ndarray
    cum: np.ndarray
    first: np.ndarray
    last: np.ndarray
    length: np.ndarray
    shift: np.ndarray
    lane_start: np.ndarray
    lane_ids: np.ndarray
    lane_first: np.ndarray
    lane_last: np.ndarray


class LaneTables(NamedTuple):
    """A map's lane tables as :func:`lane_lookup` reads them (built by
    :meth:`sparq.planning.lanegraph.LaneGraph.lookup_tables`): the lane of each centerline vertex,
    each lane's first and last vertex, the vertices, the heading of the segment from each vertex
    to the next, each vertex's arc length on its lane, and each lane's width."""

    vertex_lane: np.ndarray
    lane_first: np.ndarray
    lane_last: np.ndarray
    xy: np.ndarray
    seg_heading: np.ndarray
    vertex_s: np.ndarray
    lane_width: np.ndarray


@njit(cache=True, error_model="numpy")
def hermite_coefficients(p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, v1: np.ndarray,
                         dur: np.ndarray) -> np.ndarray:
    """``[2E, 4]`` cubic coefficients ``[p0, v0, c, d]`` (rows: x of every edge, then y) of the
    Hermite edges ``p(t) = p0 + v0 t + c t^2 + d t^3`` over ``dur [E]`` (already >= 1e-9)."""
    E = p0.shape[0]
    coef = np.empty((2 * E, 4))
    for e in range(E):
        inv = 1.0 / dur[e]
        for a in range(2):
            dp = p1[e, a] - p0[e, a]
            r = a * E + e
            coef[r, 0] = p0[e, a]
            coef[r, 1] = v0[e, a]
            coef[r, 2] = (3.0 * dp * inv - 2.0 * v0[e, a] - v1[e, a]) * inv
            coef[r, 3] = (-2.0 * dp * inv + v0[e, a] + v1[e, a]) * (inv * inv)
    return coef


@njit(cache=True, error_model="numpy")
def edge_samples(pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, p0: np.ndarray, p1: np.ndarray,
                 v1: np.ndarray, dur_raw: np.ndarray, dur: np.ndarray, t: np.ndarray,
                 cos_h0: np.ndarray, sin_h0: np.ndarray, limits: EdgeLimits):
    """Samples and feasibility of Hermite edges from their polynomial values (see
    :func:`sparq.planning.tree.hermite_edges` for the rules).

    ``pos``, ``vel``, ``acc`` are ``[2E, K+1]`` (x rows, then y rows). Returns ``samples
    [E, K+1, 6]`` (the heading column left for the caller), the heading unit vector ``ux, uy
    [E, K+1]``, ``feasible [E]`` (all checks but the heading-step bound) and, for the ``R``
    edges that ever drop below ``curvature_min_speed`` (``slow_rows [R]``, the first ``R`` rows
    of the next three arrays), the operands of that bound: the heading change of every step is
    ``arctan2(turn_y, turn_x)`` and must be at most ``turn_limit`` (``inf`` where the step
    touches no slow sample)."""
    min_speed, max_lon, max_lat, kmax = limits.min_speed, limits.max_lon, limits.max_lat, limits.kmax
    curvature_min_speed, heading_tol = limits.curvature_min_speed, limits.heading_tol
    E = p0.shape[0]
    n = t.shape[0]
    samples = np.empty((E, n, 6))
    ux = np.empty((E, n))
    uy = np.empty((E, n))
    feasible = np.empty(E, np.bool_)
    slow_rows = np.empty(E, np.int64)
    turn_y = np.empty((E, n))
    turn_x = np.empty((E, n))
    turn_limit = np.empty((E, n))
    sp = np.empty(n)
    inv_speed = np.empty(n)
    slow = np.empty(n, np.bool_)
    stop_t = t[n - 1] - 1e-9
    R = 0
    for e in range(E):
        stops = dur_raw[e] < stop_t
        after_t = dur[e] + 1e-9
        any_slow = False
        for k in range(n):
            px, py = pos[e, k], pos[E + e, k]
            vx, vy = vel[e, k], vel[E + e, k]
            if stops and t[k] > after_t:  # standing still at p1 after the arrival
                px, py, vx, vy = p1[e, 0], p1[e, 1], v1[e, 0], v1[e, 1]
            samples[e, k, _PX] = px
            samples[e, k, _PY] = py
            s = math.sqrt(vx * vx + vy * vy)
            iv = 1.0 / max(s, 1e-12)
            sp[k] = s
            inv_speed[k] = iv
            ux[e, k] = vx * iv
            uy[e, k] = vy * iv
            slow[k] = s < curvature_min_speed
            any_slow |= slow[k]
        if any_slow:
            # Direction of motion held where the velocity vanishes (from the start heading);
            # a turn of it by more than pi/2 between samples is a reversal: the heading keeps
            # pointing forward and the speed turns negative.
            fx, fy = cos_h0[e], sin_h0[e]
            sign = 1.0
            for k in range(n):
                gx, gy = fx, fy
                if sp[k] > 1e-9:
                    gx, gy = ux[e, k], uy[e, k]
                if gx * fx + gy * fy < 0.0:
                    sign = -sign
                fx, fy = gx, gy
                ux[e, k] = gx * sign
                uy[e, k] = gy * sign
                sp[k] = sp[k] * sign
        ok = True
        for k in range(n):
            ax, ay = acc[e, k], acc[E + e, k]
            if stops and t[k] > after_t:
                ax, ay = 0.0, 0.0
            hx, hy = ux[e, k], uy[e, k]
            a_lon = ax * hx
            a_lon += ay * hy
            a_lat = hx * ay
            a_lat -= hy * ax
            curvature = a_lat * (inv_speed[k] * inv_speed[k])
            ok &= abs(a_lon) <= max_lon
            ok &= abs(a_lat) <= max_lat
            if not (any_slow and slow[k]):
                ok &= abs(curvature) <= kmax
            if any_slow:
                curvature = min(max(curvature, -kmax), kmax)
                ok &= sp[k] >= min_speed
            samples[e, k, _PSPEED] = sp[k]
            samples[e, k, _PACCEL] = a_lon
            samples[e, k, _PCURVATURE] = curvature
        feasible[e] = ok
        if any_slow:
            # Heading-step bound on every step that touches a slow sample.
            hx_prev, hy_prev = cos_h0[e], sin_h0[e]
            qx_prev, qy_prev = p0[e, 0], p0[e, 1]
            for k in range(n):
                hx, hy = ux[e, k], uy[e, k]
                qx, qy = samples[e, k, _PX], samples[e, k, _PY]
                if slow[k] or (k > 0 and slow[k - 1]):
                    turn_y[R, k] = abs(hx_prev * hy - hy_prev * hx)
                    turn_x[R, k] = hx_prev * hx + hy_prev * hy
                    turn_limit[R, k] = kmax * math.hypot(qx - qx_prev, qy - qy_prev) + heading_tol
                else:
                    turn_y[R, k], turn_x[R, k], turn_limit[R, k] = 0.0, 1.0, math.inf
                hx_prev, hy_prev, qx_prev, qy_prev = hx, hy, qx, qy
            slow_rows[R] = e
            R += 1
    return samples, ux, uy, feasible, slow_rows[:R], turn_y[:R], turn_x[:R], turn_limit[:R]


@njit(cache=True, error_model="numpy")
def longitudinal(speed: np.ndarray, accel: np.ndarray, tau: float, v_max: float):
    """:func:`sparq.planning.tree.longitudinal_targets` for every speed ``[n]`` and
    acceleration ``[A]``: ``ds, v_end, arrival [n, A]``, the same values."""
    n, A = speed.shape[0], accel.shape[0]
    ds = np.empty((n, A))
    v_end = np.empty((n, A))
    arrival = np.empty((n, A))
    for i in range(n):
        v = speed[i]
        for j in range(A):
            a = accel[j]
            v_raw = v + a * tau
            v_end[i, j] = min(max(v_raw, 0.0), v_max)
            if v_raw < 0.0:  # stops after t_stop and stays stopped
                t_stop = v / -min(a, -1e-12)
                ds[i, j], arrival[i, j] = 0.5 * v * t_stop, t_stop
                continue
            arrival[i, j] = tau
            if not v_raw > v_max:
                ds[i, j] = v * tau + (0.5 * tau * tau) * a
            elif v >= v_max:  # above v_max: linearly to v_max
                ds[i, j] = 0.5 * (v + v_max) * tau
            else:  # reaches v_max at t_cap and holds it
                t_cap = min(max((v_max - v) / max(a, 1e-12), 0.0), tau)
                ds[i, j] = v * t_cap + 0.5 * a * t_cap * t_cap + v_max * (tau - t_cap)
    return ds, v_end, arrival


@njit(cache=True, error_model="numpy")
def lane_chains(lanes: np.ndarray):
    """The distinct lanes (ascending) among ``lanes [n, 3]`` (-1: none) and, per entry, the
    index of its lane among them (0 where none): ``np.unique(..., return_inverse=True)``."""
    uniq = np.empty(lanes.size, np.int64)
    U = 0
    for x in lanes.ravel():
        if x < 0:
            continue
        p = 0
        while p < U and uniq[p] < x:
            p += 1
        if p < U and uniq[p] == x:
            continue
        for q in range(U, p, -1):  # insert x at p
            uniq[q] = uniq[q - 1]
        uniq[p] = x
        U += 1
    chain = np.zeros(lanes.shape, np.int64)
    for i in range(lanes.shape[0]):
        for j in range(lanes.shape[1]):
            if lanes[i, j] >= 0:
                while uniq[chain[i, j]] != lanes[i, j]:
                    chain[i, j] += 1
    return uniq[:U], chain


@njit(cache=True, error_model="numpy")
def gather_stage(traj: np.ndarray, samples: np.ndarray, rows: np.ndarray, start: int) -> None:
    """``traj[p, start:start + K] = samples[rows[p], 1:]`` for every plan ``p < len(rows)``
    (one stage of the plans, without a temporary copy)."""
    K = samples.shape[1] - 1
    for p in range(rows.shape[0]):
        r = rows[p]
        for k in range(K):
            for c in range(samples.shape[2]):
                traj[p, start + k, c] = samples[r, k + 1, c]


# ----------------------------------------------------------------------------------------------
# Lane chains (the arrays of a :class:`sparq.planning.lanegraph.ChainBatch`)


@njit(cache=True, error_model="numpy")
def chain_project(chains: ChainArrays, k: np.ndarray, pts: np.ndarray):
    """Arc length and signed lateral offset of ``pts [M, 2]`` on chains ``k [M]``: the same
    values as :meth:`ChainBatch.project` (nearest vertex, then the foot point on its two
    adjacent segments)."""
    xy, seg_dir, cum, first, last, shift = (chains.xy, chains.seg_dir, chains.cum, chains.first, chains.last,
                                            chains.shift)
    M = k.shape[0]
    s_out = np.empty(M)
    d_out = np.empty(M)
    for i in range(M):
        c = k[i]
        qx, qy = pts[i, 0], pts[i, 1]
        v = first[c]
        best = math.inf
        for p in range(first[c], last[c] + 1):
            dx, dy = xy[p, 0] - qx, xy[p, 1] - qy
            d2 = dx * dx + dy * dy
            if d2 < best:
                best, v = d2, p
        best_d2, best_along, best_cross, best_a = math.inf, 0.0, 0.0, 0
        for side in range(2):
            a = max(v - 1, first[c]) if side == 0 else min(v, last[c] - 1)
            ax, ay = qx - xy[a, 0], qy - xy[a, 1]
            dx, dy = seg_dir[a, 0], seg_dir[a, 1]
            along = min(max(ax * dx + ay * dy, 0.0), cum[a + 1] - cum[a])
            ex, ey = ax - along * dx, ay - along * dy
            d2 = ex * ex + ey * ey
            if side == 0 or d2 < best_d2:
                best_d2, best_along, best_cross, best_a = d2, along, dx * ay - dy * ax, a
        s_out[i] = cum[best_a] - shift[c] + best_along
        d_out[i] = math.sqrt(best_d2) * (1.0 if best_cross >= 0 else -1.0)
    return s_out, d_out


@njit(cache=True, error_model="numpy")
def _bisect_right(a: np.ndarray, x: float) -> int:
    """Number of entries of the ascending array ``a`` that are <= ``x``:
    ``np.searchsorted(a, x, side="right")`` (a loop compiles much faster)."""
    lo, hi = 0, a.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if x < a[mid]:
            hi = mid
        else:
            lo = mid + 1
    return lo


@njit(cache=True, error_model="numpy", inline="always")
def _chain_segment(chains: ChainArrays, c: int, s: float) -> int:
    """Segment of chain ``c`` under arc length ``s`` (clamped to the chain)."""
    q = min(max(s, 0.0), chains.length[c]) + chains.shift[c]
    seg = _bisect_right(chains.cum, q) - 1
    return min(max(seg, chains.first[c]), chains.last[c] - 1)


@njit(cache=True, error_model="numpy")
def chain_interpolate_tangent(chains: ChainArrays, k: np.ndarray, s: np.ndarray):
    """Points and unit tangents ``[M, 2]`` at arc lengths ``s [M]`` on chains ``k [M]``: the
    same values as :meth:`ChainBatch.interpolate_tangent`."""
    xy, seg_dir, vertex_tangent, cum, shift = chains.xy, chains.seg_dir, chains.vertex_tangent, chains.cum, chains.shift
    M = k.shape[0]
    out_xy = np.empty((M, 2))
    out_tan = np.empty((M, 2))
    for i in range(M):
        c = k[i]
        seg = _chain_segment(chains, c, s[i])
        along = s[i] + shift[c] - cum[seg]  # unclamped: extrapolates at the ends
        out_xy[i, 0] = xy[seg, 0] + along * seg_dir[seg, 0]
        out_xy[i, 1] = xy[seg, 1] + along * seg_dir[seg, 1]
        w = min(max(along / max(cum[seg + 1] - cum[seg], 1e-12), 0.0), 1.0)
        tx = vertex_tangent[seg, 0] + w * (vertex_tangent[seg + 1, 0] - vertex_tangent[seg, 0])
        ty = vertex_tangent[seg, 1] + w * (vertex_tangent[seg + 1, 1] - vertex_tangent[seg, 1])
        norm = max(math.sqrt(tx * tx + ty * ty), 1e-12)
        out_tan[i, 0] = tx / norm
        out_tan[i, 1] = ty / norm
    return out_xy, out_tan


@njit(cache=True, error_model="numpy", inline="always")
def _locate(chains: ChainArrays, c: int, s: float):
    """Lane under arc length ``s`` of chain ``c``, the arc length within it, and whether ``s``
    lies on the chain."""
    length, shift, lane_start = chains.length, chains.shift, chains.lane_start
    q = min(max(s, 0.0), length[c]) + shift[c]
    j = _bisect_right(lane_start, q) - 1
    j = min(max(j, chains.lane_first[c]), chains.lane_last[c])
    return chains.lane_ids[j], s + shift[c] - lane_start[j], (s >= 0.0) and (s <= length[c])


# ----------------------------------------------------------------------------------------------
# Candidate terminals, their ranking, and the choice of children


@njit(cache=True, error_model="numpy")
def candidate_terminals(pos: np.ndarray, speed: np.ndarray, u_node: np.ndarray, ds: np.ndarray,
                        v_end: np.ndarray, arrival: np.ndarray, has: np.ndarray, lane_ok: np.ndarray,
                        d_lane: np.ndarray, centre: np.ndarray, tangent: np.ndarray,
                        layout: CandidateLayout, tau: float):
    """Terminal position, velocity and arrival time ``[n, C]`` of every candidate of every
    node, and whether it exists (lane terminals need their lane).

    Candidate 0 is the constant-speed primitive, 1 the comfortable stop (``ds``, ``v_end``,
    ``arrival`` column ``Na``; along the node's lane keeping its offset where it has one), then
    the lane terminals in the ``layout``. ``centre`` and ``tangent [n, 3, Na + 1, 2]`` are the
    chain points and unit tangents at ``s + ds``."""
    slot_of, accel_of, offset_of, offsets = layout.slot_of, layout.accel_of, layout.offset_of, layout.offsets
    n = pos.shape[0]
    L = slot_of.shape[0]
    na = ds.shape[1] - 1
    p1 = np.empty((n, L + 2, 2))
    v1 = np.empty((n, L + 2, 2))
    dur = np.empty((n, L + 2))
    valid = np.empty((n, L + 2), np.bool_)
    for i in range(n):
        ux, uy = u_node[i, 0], u_node[i, 1]
        reach = speed[i] * tau
        p1[i, 0, 0] = pos[i, 0] + reach * ux
        p1[i, 0, 1] = pos[i, 1] + reach * uy
        v1[i, 0, 0] = speed[i] * ux
        v1[i, 0, 1] = speed[i] * uy
        dur[i, 0] = tau
        if has[i]:  # comfortable stop along the node's lane, keeping its lateral offset
            tx, ty = tangent[i, 0, na, 0], tangent[i, 0, na, 1]
            p1[i, 1, 0] = centre[i, 0, na, 0] + d_lane[i] * -ty
            p1[i, 1, 1] = centre[i, 0, na, 1] + d_lane[i] * tx
            v1[i, 1, 0] = v_end[i, na] * tx
            v1[i, 1, 1] = v_end[i, na] * ty
        else:  # straight ahead
            p1[i, 1, 0] = pos[i, 0] + ds[i, na] * ux
            p1[i, 1, 1] = pos[i, 1] + ds[i, na] * uy
            v1[i, 1, 0] = v_end[i, na] * ux
            v1[i, 1, 1] = v_end[i, na] * uy
        dur[i, 1] = arrival[i, na]
        valid[i, 0] = True
        valid[i, 1] = True
        for j in range(L):
            c = j + 2
            sl, a = slot_of[j], accel_of[j]
            dur[i, c] = arrival[i, a]
            valid[i, c] = lane_ok[i, sl]
            if not lane_ok[i, sl]:
                p1[i, c, 0] = p1[i, c, 1] = v1[i, c, 0] = v1[i, c, 1] = 0.0
                continue
            tx, ty = tangent[i, sl, a, 0], tangent[i, sl, a, 1]
            d = offsets[offset_of[j]]
            p1[i, c, 0] = centre[i, sl, a, 0] + d * -ty
            p1[i, c, 1] = centre[i, sl, a, 1] + d * tx
            v1[i, c, 0] = v_end[i, a] * tx
            v1[i, c, 1] = v_end[i, a] * ty
    return p1, v1, dur, valid


@njit(cache=True, error_model="numpy")
def end_samples_feasible(pos: np.ndarray, speed: np.ndarray, u_node: np.ndarray, p1: np.ndarray,
                         v1: np.ndarray, dur: np.ndarray, valid: np.ndarray, limits: EdgeLimits):
    """Whether the existing candidates pass the limits at the first sample (t = 0) of their
    edge and, for edges that run the whole stage, at the last one (the values
    :func:`edge_samples` computes there).

    One check is left to the caller: the curvature at the last sample,
    ``cross^2 <= kmax^2 v1sq^3`` (numpy's power differs from a loop's in the last bit). The
    candidates it applies to are returned as flat indices ``pending`` into ``[n, C]`` with
    their ``cross^2`` and ``v1sq``; they count as feasible in ``ok`` until then."""
    tau, max_lon, max_lat, kmax = limits.tau, limits.max_lon, limits.max_lat, limits.kmax
    curvature_min_speed_sq = limits.curvature_min_speed_sq
    n, C = dur.shape
    ok = np.zeros((n, C), np.bool_)
    pending = np.empty(n * C, np.int64)
    cross_sq = np.empty(n * C)
    v1_sq = np.empty(n * C)
    P = 0
    A2, B2 = max_lon * max_lon, max_lat * max_lat
    full_t = tau - 1e-9
    for i in range(n):
        ux, uy = u_node[i, 0], u_node[i, 1]
        v0x, v0y = speed[i] * ux, speed[i] * uy
        v0sq = speed[i] * speed[i]
        slow0 = v0sq < curvature_min_speed_sq
        for c in range(C):
            if not valid[i, c]:
                continue
            d_ = max(dur[i, c], 1e-9)
            dpx, dpy = p1[i, c, 0] - pos[i, 0], p1[i, c, 1] - pos[i, 1]
            wx, wy = v1[i, c, 0], v1[i, c, 1]
            c2x = 2.0 * (3.0 * dpx / d_ - 2.0 * v0x - wx) / d_  # acceleration at t = 0
            c2y = 2.0 * (3.0 * dpy / d_ - 2.0 * v0y - wy) / d_
            lon0 = c2x * ux + c2y * uy
            lat0 = ux * c2y - uy * c2x
            if not (abs(lon0) <= max_lon and abs(lat0) <= max_lat and (slow0 or abs(lat0) <= kmax * v0sq)):
                continue
            # Last sample of full-stage edges: velocity v1, acceleration 2c + 6 d tau.
            v1sq = wx * wx + wy * wy
            if not (dur[i, c] >= full_t and v1sq > 1e-18):
                ok[i, c] = True
                continue
            ax = c2x + 6.0 * (-2.0 * dpx / d_ + v0x + wx) / (d_ * d_) * d_
            ay = c2y + 6.0 * (-2.0 * dpy / d_ + v0y + wy) / (d_ * d_) * d_
            dot = wx * ax + wy * ay
            cr = wx * ay - wy * ax
            if not (dot * dot <= A2 * v1sq and cr * cr <= B2 * v1sq):
                continue
            ok[i, c] = True
            if not (v1sq < curvature_min_speed_sq):
                pending[P], cross_sq[P], v1_sq[P] = i * C + c, cr * cr, v1sq
                P += 1
    return ok, pending[:P], cross_sq[:P], v1_sq[:P]


@njit(cache=True, error_model="numpy", inline="always")
def _rank_of(values: np.ndarray, i: int) -> int:
    """Position of ``values[i]`` in a stable ascending sort of ``values``."""
    r = 0
    for j in range(values.shape[0]):
        if values[j] < values[i] or (values[j] == values[i] and j < i):
            r += 1
    return r


@njit(cache=True, error_model="numpy")
def rank_candidates(u: np.ndarray, lane_ok: np.ndarray, ok: np.ndarray, p1: np.ndarray,
                    v1: np.ndarray, dur: np.ndarray, layout: CandidateLayout, inv_quantum: float,
                    hash_weights: np.ndarray):
    """Ranking of the candidates of every node (see :func:`sparq.planning.tree._expand`):
    ``rank [n, C]`` (candidate indices, best first) and the number of candidates kept per
    node ``[n]`` (the first ones of ``rank``; the others failed ``ok`` or are duplicates).

    Keys: the primitives 0 and 1, the lane terminals ``tier 1e6 + round 1e3 + stratum`` from
    the random numbers ``u [n, Na + 3 + 3 Na]`` (accelerations, lanes, offset rotations).
    Duplicates (the same terminal position, velocity and arrival time, rounded to
    ``1 / inv_quantum``, folded into one integer with ``hash_weights``) keep the best key."""
    slot_of, accel_of, offset_of, offsets = layout.slot_of, layout.accel_of, layout.offset_of, layout.offsets
    n, C = ok.shape
    na, no = accel_of.shape[0] // (3 * offsets.shape[0]), offsets.shape[0]
    others = 0
    for o in range(no):
        others += offsets[o] != 0.0
    others = max(others, 1)
    other_index = np.empty(no, np.int64)  # index of each offset among the non-centre ones
    count = 0
    for o in range(no):
        if offsets[o] != 0.0:
            count += 1
        other_index[o] = count - 1
    rank = np.empty((n, C), np.int64)
    kept = np.empty(n, np.int64)
    key = np.empty(C)
    hsh = np.empty(C, np.int64)
    lane_u = np.empty(3)
    accel_pos = np.empty(na, np.int64)
    lane_rank = np.empty(3, np.int64)
    q = np.empty(5)
    cand = np.empty(C, np.int64)
    taken = np.full(C, -1, np.int64)  # node whose kept candidates include it
    for i in range(n):
        # Strata: lanes in a random order, each walking a random permutation of the
        # accelerations from its own starting point.
        for a in range(na):
            accel_pos[a] = _rank_of(u[i, :na], a)
        m = 0
        for sl in range(3):
            lane_u[sl] = u[i, na + sl] if lane_ok[i, sl] else 2.0
            m += lane_ok[i, sl]
        m = max(m, 1)
        step = max(1, na // m)
        for sl in range(3):
            lane_rank[sl] = _rank_of(lane_u, sl)
        key[0], key[1] = 0.0, 1.0
        for j in range(slot_of.shape[0]):
            sl, a, o = slot_of[j], accel_of[j], offset_of[j]
            stratum = ((accel_pos[a] - lane_rank[sl] * step) % na) * m + lane_rank[sl]
            if offsets[o] == 0.0:
                key[j + 2] = 1e6 + stratum
            else:
                rotation = np.int64(u[i, na + 3 + sl * na + a] * others)
                rounds = (other_index[o] + rotation) % others
                key[j + 2] = 2e6 + rounds * 1e3 + stratum
        # Kept: the existing candidates in key order (stable), each unless an
        # earlier one has the same hash (duplicates keep the smallest key).
        f = 0
        for c in range(C):
            if ok[i, c]:
                cand[f] = c
                f += 1
        for x in range(1, f):  # stable insertion sort by key (a few dozen candidates)
            c = cand[x]
            y = x - 1
            while y >= 0 and key[cand[y]] > key[c]:
                cand[y + 1] = cand[y]
                y -= 1
            cand[y + 1] = c
        cnt = 0
        for x in range(f):
            c = cand[x]
            q[0], q[1], q[2], q[3], q[4] = p1[i, c, 0], p1[i, c, 1], v1[i, c, 0], v1[i, c, 1], dur[i, c]
            h = np.int64(0)
            for e in range(5):
                h += np.int64(np.rint(q[e] * inv_quantum)) * hash_weights[e]
            duplicate = False
            for y in range(cnt):
                if hsh[y] == h:
                    duplicate = True
                    break
            if not duplicate:
                hsh[cnt] = h
                rank[i, cnt] = c
                taken[c] = i
                cnt += 1
        kept[i] = cnt
        for c in range(C):  # the others after them, in candidate order
            if taken[c] != i:
                rank[i, cnt] = c
                cnt += 1
    return rank, kept


@njit(cache=True, error_model="numpy")
def window(rank: np.ndarray, kept: np.ndarray, lo: int, hi: int, nodes: np.ndarray):
    """Nodes, rank positions and candidates ``[W]`` of the kept candidates at rank positions
    ``lo <= r < hi`` of ``nodes`` (in node, then rank order)."""
    W = 0
    for i in nodes:
        W += max(min(kept[i], hi) - lo, 0)
    wn = np.empty(W, np.int64)
    wr = np.empty(W, np.int64)
    wc = np.empty(W, np.int64)
    w = 0
    for i in nodes:
        for r in range(lo, min(kept[i], hi)):
            wn[w], wr[w], wc[w] = i, r, rank[i, r]
            w += 1
    return wn, wr, wc


@njit(cache=True, error_model="numpy")
def choose(feasible: np.ndarray, row_of: np.ndarray, rank: np.ndarray, max_children: int):
    """The first ``max_children`` feasible candidates of each node in rank order: their node,
    candidate and row among the evaluated edges ``[M]``."""
    n, C = feasible.shape
    M = 0
    for i in range(n):
        f = 0
        for r in range(C):
            f += feasible[i, r]
        M += min(f, max_children)
    pn = np.empty(M, np.int64)
    pc = np.empty(M, np.int64)
    rows = np.empty(M, np.int64)
    m = 0
    for i in range(n):
        taken = 0
        for r in range(C):
            if taken == max_children:
                break
            if feasible[i, r]:
                pn[m], pc[m], rows[m] = i, rank[i, r], row_of[i, r]
                m += 1
                taken += 1
    return pn, pc, rows


@njit(cache=True, error_model="numpy")
def children_metadata(pn: np.ndarray, pc: np.ndarray, has: np.ndarray, d_lane: np.ndarray,
                      layout: CandidateLayout, comfortable_deceleration: float, chain: np.ndarray,
                      st: np.ndarray, lane_width: np.ndarray, chains: ChainArrays):
    """Per kept child ``[M]`` (node ``pn``, candidate ``pc``): kind (``KIND_*``), lane slot
    (``SLOT_*``), lateral offset (nan: none), target acceleration,
    the lane under the terminal (-1 none) and the lane, arc length and offset the child node
    is known to lie on (lane -1: to be looked up). ``st [n, 3, Na + 1]`` are the chain arc
    lengths of the terminals (chains ``chain [n, 3]``)."""
    slot_of, accel_of, offset_of = layout.slot_of, layout.accel_of, layout.offset_of
    offsets, accels = layout.offsets, layout.accels
    M = pn.shape[0]
    na = st.shape[2] - 1
    kind = np.empty(M, np.int8)
    slot = np.empty(M, np.int8)
    offset = np.empty(M)
    accel = np.empty(M)
    t_lane = np.full(M, -1, np.int64)
    node_lane = np.full(M, -1, np.int64)
    node_s = np.zeros(M)
    node_d = np.empty(M)
    for m in range(M):
        i, c = pn[m], pc[m]
        col = na
        if c >= 2:
            j = c - 2
            kind[m], slot[m] = KIND_LANE, slot_of[j]
            offset[m], accel[m] = offsets[offset_of[j]], accels[accel_of[j]]
            col = accel_of[j]
        elif c == 0:
            kind[m], slot[m], offset[m], accel[m] = KIND_CONSTANT_SPEED, SLOT_NONE, math.nan, 0.0
        else:
            kind[m], offset[m], accel[m] = KIND_COMFORT_STOP, d_lane[i], -comfortable_deceleration
            slot[m] = SLOT_CURRENT if has[i] else SLOT_NONE
        node_d[m] = 0.0 if math.isnan(offset[m]) else offset[m]
        if slot[m] < 0:
            continue
        lane, s_lane, inside = _locate(chains, chain[i, slot[m]], st[i, slot[m], col])
        t_lane[m] = lane
        # A terminal within half a lane width of its lane's centerline lies on that lane.
        if inside and abs(offset[m]) <= lane_width[lane] / 2:
            node_lane[m] = lane
        node_s[m] = s_lane
    return kind, slot, offset, accel, t_lane, node_lane, node_s, node_d


# ----------------------------------------------------------------------------------------------
# Lane look-up


@njit(cache=True, error_model="numpy")
def lane_lookup(pts: np.ndarray, headings: np.ndarray, vi: np.ndarray, tables: LaneTables, max_offset: float,
                max_heading_error: float, heading_weight: float, projections_only: bool = False):
    """Best lane, arc length and signed offset ``[M]`` of points with headings (-1 / nan where
    none): the same values as :meth:`sparq.scene.geometry.LaneIndex.lookup` (foot point inside
    the lane; with ``projections_only`` only the point's projections) given the same nearest
    vertices ``vi [M, k]``. ``max_offset`` nan: half the lane width."""
    vertex_lane, lane_first, lane_last, xy = tables.vertex_lane, tables.lane_first, tables.lane_last, tables.xy
    seg_heading, vertex_s, lane_width = tables.seg_heading, tables.vertex_s, tables.lane_width
    M, k = vi.shape
    lane = np.full(M, -1, np.int64)
    s_out = np.full(M, np.nan)
    d_out = np.full(M, np.nan)
    for i in range(M):
        px, py, h = pts[i, 0], pts[i, 1], headings[i]
        best = math.inf
        for side in range(2):  # the segment before, then after, each vertex (in that order)
            for kk in range(k):
                v = vi[i, kk]
                ln = vertex_lane[v]
                first, last = lane_first[ln], lane_last[ln]
                a, b = (max(v - 1, first), v) if side == 0 else (v, min(v + 1, last))
                degenerate = a == b
                if degenerate and a > first:
                    a -= 1
                if degenerate and a == b:
                    b += 1
                abx, aby = xy[b, 0] - xy[a, 0], xy[b, 1] - xy[a, 1]
                apx, apy = px - xy[a, 0], py - xy[a, 1]
                L2 = max(abx * abx + aby * aby, 1e-12)
                t_raw = (apx * abx + apy * aby) / L2
                t = min(max(t_raw, 0.0), 1.0)
                dx, dy = apx - t * abx, apy - t * aby
                dist = math.sqrt(dx * dx + dy * dy)
                if (a == first and t_raw < -1e-9) or (b == last and t_raw > 1 + 1e-9):
                    continue
                # a foot clamped to an interior vertex is the point's projection only in the wedge
                # outside the corner there (past the end of the segment before it / before the
                # start of the segment after it); elsewhere the adjacent segment holds the projection
                if projections_only and t_raw < 0.0 and a > first and (px - xy[a, 0]) * (xy[a, 0] - xy[a - 1, 0]) + (
                        py - xy[a, 1]) * (xy[a, 1] - xy[a - 1, 1]) <= 0.0:
                    continue
                if projections_only and t_raw > 1.0 and b < last and (px - xy[b, 0]) * (xy[b + 1, 0] - xy[b, 0]) + (
                        py - xy[b, 1]) * (xy[b + 1, 1] - xy[b, 1]) >= 0.0:
                    continue
                if not dist <= (lane_width[ln] / 2 if math.isnan(max_offset) else max_offset):
                    continue
                herr = abs(wrap_angle_at(h - seg_heading[a]))
                if not herr <= max_heading_error:
                    continue
                cost = dist + heading_weight * herr
                if cost < best:
                    best = cost
                    lane[i] = ln
                    s_out[i] = vertex_s[a] + t * math.sqrt(L2)
                    d_out[i] = dist * (1.0 if abx * apy - aby * apx >= 0 else -1.0)
    return lane, s_out, d_out
