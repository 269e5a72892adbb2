"""Compiled per-state terms of the map rules (the fast path of :class:`sparq.planning.rules.MapRules`).

For every distinct plan state: its route projection (arc length, lateral offset, route heading),
the speed limit of the route lane there, and the per-step terms of ``offroad`` (the smallest
drivable margin of the four footprint corners), ``speed_limit``, ``route_centerline_distance``
and ``route_alignment``; then, per plan, the minimum of each term over its steps. The formulas
are those of the numpy code they replace, in the same order of operations.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from sparq.scene.kernels import MarginRaster, SegmentGrid, bilinear_at, nearest_segments, wrap_angle_at


class RouteArrays(NamedTuple):
    """The route as the map-rule terms read it (built by
    :meth:`sparq.planning.rules.RouteFrame.arrays`): its segment grid, the arc length of each
    vertex, each segment's length, the vertex headings, each segment's heading change, and the
    start arc length and speed limit of each route lane."""

    grid: SegmentGrid
    cum: np.ndarray
    seg_ds: np.ndarray
    vertex_heading: np.ndarray
    seg_dheading: np.ndarray
    lane_start_s: np.ndarray
    lane_limit: np.ndarray


class TermSettings(NamedTuple):
    """The ego's box and the thresholds of the per-step terms (``conf/planner/rules.yaml``)."""

    length: float
    width: float
    speed_tolerance: float
    centerline_tolerance: float
    alignment_tolerance: float
    alignment_min_speed: float


@njit(cache=True)
def state_terms(x: np.ndarray, y: np.ndarray, heading: np.ndarray, speed: np.ndarray, route: RouteArrays,
                raster: MarginRaster, cfg: TermSettings):
    """``(s, route heading, limit [M], terms [4, M])`` of states ``x, y, heading, speed [M]``:
    terms offroad, speed_limit, route_centerline_distance, route_alignment (``inf`` where the
    state is not faster than ``alignment_min_speed``)."""
    cum, seg_ds, vertex_heading, seg_dheading = route.cum, route.seg_ds, route.vertex_heading, route.seg_dheading
    lane_start_s, lane_limit, length, width = route.lane_start_s, route.lane_limit, cfg.length, cfg.width
    M = x.shape[0]
    seg, t, d = nearest_segments(x, y, route.grid)
    s = np.empty(M)
    rh = np.empty(M)
    limit = np.empty(M)
    terms = np.empty((4, M))
    R = lane_start_s.shape[0]
    lx = (0.5 * length, 0.5 * length, -0.5 * length, -0.5 * length)
    ly = (0.5 * width, -0.5 * width, -0.5 * width, 0.5 * width)
    for m in range(M):
        k = seg[m]
        s[m] = cum[k] + t[m] * seg_ds[k]
        rh[m] = wrap_angle_at(vertex_heading[k] + seg_dheading[k] * t[m])
        lane = 0  # the route lane at s: the last one starting at or before it (first/last beyond the ends)
        while lane + 1 < R and lane_start_s[lane + 1] <= s[m]:
            lane += 1
        limit[m] = lane_limit[lane]
        c, sn = math.cos(heading[m]), math.sin(heading[m])
        margin = math.inf
        for q in range(4):
            px = x[m] + (c * lx[q] - sn * ly[q])
            py = y[m] + (sn * lx[q] + c * ly[q])
            margin = min(margin, bilinear_at(raster, px, py))
        terms[0, m] = margin
        terms[1, m] = limit[m] + cfg.speed_tolerance - speed[m]
        terms[2, m] = cfg.centerline_tolerance - abs(d[m])
        if speed[m] > cfg.alignment_min_speed:
            terms[3, m] = cfg.alignment_tolerance - abs(wrap_angle_at(heading[m] - rh[m]))
        else:
            terms[3, m] = math.inf
    return s, rh, limit, terms


@njit(cache=True)
def worst_over_steps(terms: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``[K, N]`` minimum over steps ``1..T`` of each term row ``terms [K, M]``, state
    ``index [N, T + 1]`` at each plan step."""
    K, N, T1 = terms.shape[0], index.shape[0], index.shape[1]
    out = np.full((K, N), math.inf)
    for n in range(N):
        for t in range(1, T1):
            i = index[n, t]
            for k in range(K):
                if terms[k, i] < out[k, n]:
                    out[k, n] = terms[k, i]
    return out
