"""Per-map lane structures shared by the predictors and the trajectory tree.

:class:`LaneGraph` wraps a map once: its :class:`~sparq.scene.geometry.LaneIndex`, the lane
lengths, the *straightest successor* of every lane (the successor with the smallest heading
change at the joint) and, built lazily and memoised, successor *chains*: a lane's centerline
joined with the centerlines of the lanes that follow it (along the route where the route
continues, else the straightest successor) up to a look-ahead distance. A chain is one polyline
with its own arc length, so "advance ``s`` metres along the lane and whatever comes after it" is
a single interpolation.

:class:`ChainBatch` concatenates several chains so that points on many chains (one chain index
per query) are interpolated in one vectorised call. Beyond either end of a chain the polyline is
extended straight along its end tangent. Headings are interpolated between vertex tangents, so
points offset laterally from a chain move continuously.

:func:`lane_graph` returns the memoised :class:`LaneGraph` of a map (keyed on the map object, so
scenes that share a map -- edits such as ``remove_agent``/``add_agent`` do -- share it).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit

from sparq.planning._tree_kernels import ChainArrays, LaneTables, lane_lookup
from sparq.scene.geometry import LaneIndex, MapWeakRef
from sparq.scene.model import NO_LANE, MapData, wrap_angle


@dataclass(frozen=True, eq=False)
class Chain:
    """One lane followed by its successors, as a single polyline."""

    xy: np.ndarray  # [P, 2] vertices (duplicate joints dropped)
    cum: np.ndarray  # [P] arc length from the chain start
    lanes: np.ndarray  # [K] lane indices along the chain, first = the start lane
    lane_start: np.ndarray  # [K] chain arc length where each lane starts

    @property
    def length(self) -> float:
        return float(self.cum[-1])

    def lane_at(self, s: np.ndarray) -> np.ndarray:
        """Lane index under chain arc length ``s`` (first/last lane beyond the ends)."""
        k = np.clip(np.searchsorted(self.lane_start, s, side="right") - 1, 0, len(self.lanes) - 1)
        return self.lanes[k]

    @cached_property
    def seg_dir(self) -> np.ndarray:
        """``[P, 2]`` unit direction of each segment (the last row repeats the last segment)."""
        d = np.diff(self.xy, axis=0)
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        return np.concatenate([d, d[-1:]], axis=0)

    @cached_property
    def vertex_tangent(self) -> np.ndarray:
        """``[P, 2]`` unit tangent at each vertex: mean direction of its adjacent segments."""
        d = self.seg_dir
        before = np.concatenate([d[:1], d[:-1]], axis=0)
        t = before + d
        return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)


@njit(cache=True, error_model="numpy")
def _chain_polyline(lane_xy: np.ndarray, lane_offsets: np.ndarray, lanes: np.ndarray):
    """The polyline of the lanes ``lanes`` joined end to end: vertices ``xy [P, 2]`` (a lane's
    first vertex dropped where it repeats the previous lane's last one within 1e-6 m, then
    every vertex within 1e-9 m of its predecessor), arc length ``cum [P]``, and the
    :attr:`Chain.seg_dir` and :attr:`Chain.vertex_tangent` of that polyline (the same values
    as those properties compute)."""
    total = 0
    for ln in lanes:
        total += lane_offsets[ln + 1] - lane_offsets[ln]
    raw = np.empty((total, 2))
    R = 0
    for idx in range(lanes.shape[0]):
        a, b = lane_offsets[lanes[idx]], lane_offsets[lanes[idx] + 1]
        if idx > 0:
            dx, dy = raw[R - 1, 0] - lane_xy[a, 0], raw[R - 1, 1] - lane_xy[a, 1]
            if math.sqrt(dx * dx + dy * dy) < 1e-6:
                a += 1
        for v in range(a, b):
            raw[R, 0], raw[R, 1] = lane_xy[v, 0], lane_xy[v, 1]
            R += 1
    xy = np.empty((R, 2))
    P = 0
    for v in range(R):
        if v > 0:
            dx, dy = raw[v, 0] - raw[v - 1, 0], raw[v, 1] - raw[v - 1, 1]
            if not math.sqrt(dx * dx + dy * dy) > 1e-9:
                continue
        xy[P, 0], xy[P, 1] = raw[v, 0], raw[v, 1]
        P += 1
    xy = xy[:P]
    cum = np.empty(P)
    seg_dir = np.empty((P, 2))
    tangent = np.empty((P, 2))
    if P == 0:
        return xy, cum, seg_dir, tangent
    cum[0] = 0.0
    for v in range(P - 1):
        dx, dy = xy[v + 1, 0] - xy[v, 0], xy[v + 1, 1] - xy[v, 1]
        norm = math.sqrt(dx * dx + dy * dy)
        cum[v + 1] = cum[v] + norm
        norm = max(norm, 1e-12)
        seg_dir[v, 0], seg_dir[v, 1] = dx / norm, dy / norm
    if P >= 2:
        seg_dir[P - 1, 0], seg_dir[P - 1, 1] = seg_dir[P - 2, 0], seg_dir[P - 2, 1]
        for v in range(P):
            b = v - 1 if v > 0 else 0
            tx, ty = seg_dir[b, 0] + seg_dir[v, 0], seg_dir[b, 1] + seg_dir[v, 1]
            norm = max(math.sqrt(tx * tx + ty * ty), 1e-12)
            tangent[v, 0], tangent[v, 1] = tx / norm, ty / norm
    return xy, cum, seg_dir, tangent


class LaneGraph(MapWeakRef):
    """A map's lane index, straightest successors and memoised successor chains (the map is held
    weakly: graphs are memoised per map)."""

    def __init__(self, m: MapData, lane_index: LaneIndex | None = None) -> None:
        self._hold(m)
        self.index = lane_index if lane_index is not None else LaneIndex(m)
        L = m.num_lanes
        off = m.lane_offsets
        xy = m.lane_xy
        d0 = xy[off[:-1] + 1] - xy[off[:-1]]
        d1 = xy[off[1:] - 1] - xy[off[1:] - 2]
        self.lane_start_heading = np.arctan2(d0[:, 1], d0[:, 0])
        self.lane_end_heading = np.arctan2(d1[:, 1], d1[:, 0])
        self.lane_length = self.index.lane_length
        src = np.repeat(np.arange(L), np.diff(m.lane_succ_offsets))
        dst = m.lane_succ
        turn = np.abs(wrap_angle(self.lane_start_heading[dst] - self.lane_end_heading[src]))
        order = np.lexsort((dst, turn, src))  # by lane, then smallest turn, then lowest index
        src_o, dst_o = src[order], dst[order]
        first = np.ones(len(order), bool)
        first[1:] = src_o[1:] != src_o[:-1]
        self.straightest = np.full(L, NO_LANE, np.int64)
        self.straightest[src_o[first]] = dst_o[first]
        self._chains: dict[tuple, Chain] = {}

    @cached_property
    def segment_heading(self) -> np.ndarray:
        """``[V]`` heading (rad) of the centerline segment from each vertex of ``map.lane_xy``
        to the next (the last entry, after which no segment starts, is 0)."""
        d = np.diff(self.map.lane_xy, axis=0)
        return np.append(np.arctan2(d[:, 1], d[:, 0]), 0.0)

    def nearest_vertices(self, points: np.ndarray) -> np.ndarray:
        """``[M, k]`` the ``LaneIndex``'s k nearest centerline vertices of each point."""
        index = self.index
        return np.asarray(index.tree.query(points, k=index.k)[1], np.int64).reshape(len(points), -1)

    def lookup_tables(self) -> LaneTables:
        """The map's lane tables as the compiled lane look-up
        (``sparq.planning._tree_kernels.lane_lookup``) takes them."""
        index, m = self.index, self.map
        return LaneTables(index.vertex_lane, index.lane_first, index.lane_last, m.lane_xy, self.segment_heading,
                          index.vertex_s, m.lane_width)

    def match(self, points: np.ndarray, headings: np.ndarray, max_offset: float, max_heading_error: float,
              heading_weight: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lane, arc length and signed offset ``[M]`` of points with headings (-1 / nan where
        none): :meth:`LaneIndex.lookup` with ``projections_only`` (the point's projections,
        none beyond a lane's ends: SPEC 4), compiled."""
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
        hdg = np.ascontiguousarray(headings, dtype=np.float64).reshape(-1)
        if len(hdg) != len(pts):
            raise ValueError(f"headings: expected {len(pts)} (one per point), got {len(hdg)}")
        if not np.isfinite(pts).all():
            raise ValueError(f"points: {int((~np.isfinite(pts).all(axis=1)).sum())} of {len(pts)} are not finite")
        if len(pts) == 0:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        return lane_lookup(pts, hdg, self.nearest_vertices(pts), self.lookup_tables(), float(max_offset),
                           float(max_heading_error), float(heading_weight), True)

    def next_lane(self, lane: int, route: tuple[int, ...] = ()) -> int:
        """The lane after ``lane``: the route's next lane when the route continues through
        ``lane`` to one of its successors, else the straightest successor (-1 at a dead end)."""
        if route:
            succ = self.map.successors(lane)
            for i, r in enumerate(route[:-1]):
                if r == lane and route[i + 1] in succ:
                    return int(route[i + 1])
        return int(self.straightest[lane])

    def chain(self, lane: int, lookahead: float, max_lanes: int, route: tuple[int, ...] = ()) -> Chain:
        """``lane`` and its successors until the chain extends ``lookahead`` m past the end of
        ``lane`` or holds ``max_lanes`` lanes (memoised)."""
        key = (int(lane), float(lookahead), int(max_lanes), tuple(int(r) for r in route))
        hit = self._chains.get(key)
        if hit is not None:
            return hit
        m = self.map
        lanes = [int(lane)]
        need = self.lane_length[lane] + lookahead
        total = self.lane_length[lane]
        while total < need and len(lanes) < max_lanes:
            nxt = self.next_lane(lanes[-1], key[3])
            if nxt == NO_LANE:
                break
            lanes.append(nxt)
            total += self.lane_length[nxt]
        starts, s = [], 0.0
        for ln in lanes:
            starts.append(s)
            s += float(self.lane_length[ln])
        lanes_arr = np.asarray(lanes, np.int64)
        xy, cum, seg_dir, tangent = _chain_polyline(m.lane_xy, m.lane_offsets, lanes_arr)
        ch = Chain(xy=xy, cum=cum, lanes=lanes_arr, lane_start=np.asarray(starts))
        if len(xy) >= 2:  # the cached properties, computed in the same pass
            ch.__dict__["seg_dir"], ch.__dict__["vertex_tangent"] = seg_dir, tangent
        self._chains[key] = ch
        return ch


class ChainBatch:
    """Several chains concatenated for vectorised interpolation (one chain index per query)."""

    def __init__(self, chains: list[Chain]) -> None:
        self.chains = chains
        n = np.array([len(c.xy) for c in chains], np.int64)
        self.first = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64)
        self.last = self.first + n - 1
        self.length = np.array([c.length for c in chains])
        self.xy = np.concatenate([c.xy for c in chains], axis=0)
        # Chains laid end to end with a 1 m gap keep one global, increasing arc length.
        self.shift = np.concatenate([[0.0], np.cumsum(self.length + 1.0)[:-1]])
        self.cum = np.concatenate([c.cum + sh for c, sh in zip(chains, self.shift)])
        self.seg_dir = np.concatenate([c.seg_dir for c in chains], axis=0)
        self.vertex_tangent = np.concatenate([c.vertex_tangent for c in chains], axis=0)
        self.lane_start = np.concatenate([c.lane_start + sh for c, sh in zip(chains, self.shift)])
        self.lane_ids = np.concatenate([c.lanes for c in chains])
        nl = np.array([len(c.lanes) for c in chains], np.int64)
        self.lane_first = np.concatenate([[0], np.cumsum(nl)[:-1]]).astype(np.int64)
        self.lane_last = self.lane_first + nl - 1

    def arrays(self) -> ChainArrays:
        """The chains as the compiled kernels take them."""
        return ChainArrays(self.xy, self.seg_dir, self.vertex_tangent, self.cum, self.first, self.last, self.length,
                           self.shift, self.lane_start, self.lane_ids, self.lane_first, self.lane_last)

    def interpolate_tangent(self, k: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points ``[..., 2]`` and unit tangents ``[..., 2]`` at arc length ``s`` on chains ``k``
        (broadcast); straight extension along the end tangents outside ``[0, length]``.
        Tangents are interpolated between vertex tangents, so they turn continuously."""
        k = np.asarray(k, np.int64)
        s = np.asarray(s, np.float64)
        shift = self.shift[k]
        q = np.minimum(np.maximum(s, 0.0), self.length[k]) + shift
        seg = np.searchsorted(self.cum, q, side="right") - 1
        seg = np.minimum(np.maximum(seg, self.first[k]), self.last[k] - 1)
        along = s + shift - self.cum[seg]  # unclamped: extrapolates at the ends
        xy = self.xy[seg] + along[..., None] * self.seg_dir[seg]
        w = along / np.maximum(self.cum[seg + 1] - self.cum[seg], 1e-12)
        w = np.minimum(np.maximum(w, 0.0), 1.0)[..., None]
        tan = self.vertex_tangent[seg]
        tan = tan + w * (self.vertex_tangent[seg + 1] - tan)
        tan /= np.maximum(np.sqrt(tan[..., :1] ** 2 + tan[..., 1:] ** 2), 1e-12)
        return xy, tan

    def interpolate(self, k: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points ``[..., 2]`` and tangent headings ``[...]`` (rad); see :meth:`interpolate_tangent`."""
        xy, tan = self.interpolate_tangent(k, s)
        return xy, np.arctan2(tan[..., 1], tan[..., 0])

    def lane_at(self, k: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Lane index under arc length ``s`` of chains ``k`` (first/last lane beyond the ends)."""
        k, s = np.broadcast_arrays(np.asarray(k, np.int64), np.asarray(s, np.float64))
        q = np.clip(s, 0.0, self.length[k]) + self.shift[k]
        j = np.clip(np.searchsorted(self.lane_start, q, side="right") - 1, self.lane_first[k],
                    self.lane_last[k])
        return self.lane_ids[j]

    def project(self, k: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length ``s [M]`` and signed lateral offset ``d [M]`` (left positive) of
        ``points [M, 2]`` on chains ``k [M]``: the nearest vertex (brute force over the chain:
        chains are short, and a per-chain search tree would cost more to build than it saves),
        then the foot point on its two adjacent segments."""
        k = np.asarray(k, np.int64).reshape(-1)
        pts = np.asarray(points, np.float64).reshape(-1, 2)
        M = len(k)
        if M == 0:
            return np.zeros(0), np.zeros(0)
        v = np.empty(M, np.int64)
        for c in set(k.tolist()):  # a handful of chains per call: brute force, nothing to build
            sel = np.flatnonzero(k == c)
            xy = self.chains[c].xy
            q = pts[sel]
            d2 = (xy[None, :, 0] - q[:, :1]) ** 2 + (xy[None, :, 1] - q[:, 1:]) ** 2
            v[sel] = self.first[c] + np.argmin(d2, axis=1)
        first, last = self.first[k], self.last[k]
        a_idx = np.stack([np.maximum(v - 1, first), np.minimum(v, last - 1)], axis=1)  # [M, 2] segment starts
        A, D = self.xy[a_idx], self.seg_dir[a_idx]
        L = self.cum[a_idx + 1] - self.cum[a_idx]
        ap = pts[:, None, :] - A
        along = np.clip(np.sum(ap * D, axis=-1), 0.0, L)
        diff = ap - along[..., None] * D
        dist2 = np.sum(diff * diff, axis=-1)
        j = np.argmin(dist2, axis=1)
        r = np.arange(M)
        cross = D[r, j, 0] * ap[r, j, 1] - D[r, j, 1] * ap[r, j, 0]
        s = self.cum[a_idx[r, j]] - self.shift[k] + along[r, j]
        d = np.sqrt(dist2[r, j]) * np.where(cross >= 0, 1.0, -1.0)
        return s, d


_GRAPHS: weakref.WeakKeyDictionary[MapData, LaneGraph] = weakref.WeakKeyDictionary()


def lane_graph(m: MapData, lane_index: LaneIndex | LaneGraph | None = None) -> LaneGraph:
    """The memoised :class:`LaneGraph` of map ``m`` (a given ``lane_index`` of ``m`` is reused;
    a given graph is returned as it is)."""
    if isinstance(lane_index, LaneGraph):
        return lane_index
    g = _GRAPHS.get(m)
    if g is None or (lane_index is not None and g.index is not lane_index):
        g = LaneGraph(m, lane_index)
        _GRAPHS[m] = g
    return g
