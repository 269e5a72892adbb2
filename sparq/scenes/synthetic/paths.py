"""Agent paths: where many bodies are along their paths at many times.

Every simulated body follows a path: a vehicle the centerlines of a lane sequence (a *lane
path*), a pedestrian a sidewalk or a crossing (a *free path*). A lane path stores only its
lanes and where each starts along it; poses come from the map's own lane polylines, packed once
per scene, so no polyline is copied per route. Everything is evaluated for all bodies and steps
with a few ``np.interp`` calls (:meth:`PathSet.pose`).
"""

from __future__ import annotations

import numpy as np


class PackedPolylines:
    """Polylines concatenated on one arc-length axis (consecutive ones 1 m apart), each extended
    straight by ``extension`` m past its end (and, with ``extend_start``, before its start).

    ``xy`` holds all points, ``offsets [P+1]`` where each polyline starts (CSR layout).
    """

    def __init__(self, xy: np.ndarray, offsets: np.ndarray, extension: float, extend_start: bool = False) -> None:
        first, last = offsets[:-1], offsets[1:] - 1
        P = len(first)
        d_end = xy[last] - xy[last - 1]
        tail = xy[last] + d_end * (extension / np.hypot(d_end[:, 0], d_end[:, 1]))[:, None]
        pre = 1 if extend_start else 0  # points added before / after each polyline
        n = np.diff(offsets) + 1 + pre
        new_first = np.concatenate([[0], np.cumsum(n)[:-1]])
        out = np.empty((len(xy) + P * (1 + pre), 2))
        owner = np.repeat(np.arange(P), np.diff(offsets))
        out[np.arange(len(xy)) + (1 + pre) * owner + pre] = xy
        out[new_first + n - 1] = tail
        if extend_start:
            d0 = xy[first + 1] - xy[first]
            out[new_first] = xy[first] - d0 * (extension / np.hypot(d0[:, 0], d0[:, 1]))[:, None]
        xy, first = out, new_first
        last = first + n - 1
        d = np.diff(xy, axis=0)
        seg = np.sqrt(np.sum(d * d, axis=1))
        inner = np.ones(len(seg), bool)
        inner[last[:-1]] = False  # the joint between one polyline's end and the next one's start
        cum = np.concatenate([[0.0], np.cumsum(np.where(inner, seg, 1.0))])
        self.xy, self.s = xy, cum
        self.base = cum[first] + (extension if extend_start else 0.0)  # arc length of each real start
        self.end = cum[last]  # arc length of each extended end
        self.start = cum[first]

    @staticmethod
    def from_list(polys: list[np.ndarray], extension: float, extend_start: bool = False) -> PackedPolylines:
        offsets = np.concatenate([[0], np.cumsum([len(p) for p in polys])])
        return PackedPolylines(np.concatenate(polys, axis=0), offsets, extension, extend_start)

    def pose(self, index: np.ndarray, s: np.ndarray, chord: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, y and tangent heading at arc lengths ``s`` (from each real start) on polylines
        ``index``; the heading is that of the chord of length ``chord`` centred on the point
        (smooth along densely sampled curves)."""
        lo, hi = self.start[index], self.end[index]
        g = np.clip(self.base[index] + s, lo, hi)
        gm, gp = np.maximum(g - 0.5 * chord, lo), np.minimum(g + 0.5 * chord, hi)
        x, y = np.interp(g, self.s, self.xy[:, 0]), np.interp(g, self.s, self.xy[:, 1])
        dx = np.interp(gp, self.s, self.xy[:, 0]) - np.interp(gm, self.s, self.xy[:, 0])
        dy = np.interp(gp, self.s, self.xy[:, 1]) - np.interp(gm, self.s, self.xy[:, 1])
        return x, y, np.arctan2(dy, dx)


class PathSet:
    """Distinct paths; lane paths are deduplicated by their lane sequence.

    Bodies that run past the end of a path keep going straight along its last direction (up to
    ``extension`` m), and pedestrians may start before a free path's start (from the same
    distance back).
    """

    def __init__(self, lane_xy: np.ndarray, lane_offsets: np.ndarray, lane_length: np.ndarray,
                 extension: float) -> None:
        self._lane_xy, self._lane_offsets = lane_xy, lane_offsets
        self._lane_length = np.asarray(lane_length)
        self.extension = float(extension)
        self.lane_seq: list[tuple[int, ...]] = []  # () for free paths
        self.lane_start: list[np.ndarray] = []  # arc length where each lane of the sequence starts
        self.free_poly: list[np.ndarray | None] = []
        self._index: dict[tuple[int, ...], int] = {}
        self._memo: dict = {}  # packed polylines and lane tables, built once

    def __len__(self) -> int:
        return len(self.lane_seq)

    def lane_path(self, lanes: tuple[int, ...]) -> int:
        """Index of the path along ``lanes`` (consecutive successors; created on first use)."""
        lanes = tuple(int(x) for x in lanes)
        idx = self._index.get(lanes)
        if idx is None:
            idx = self._index[lanes] = len(self.lane_seq)
            self.lane_seq.append(lanes)
            self.lane_start.append(np.concatenate([[0.0], np.cumsum(self._lane_length[list(lanes)])]))
            self.free_poly.append(None)
        return idx

    def free_path(self, poly: np.ndarray) -> int:
        """Index of a new path along the polyline ``poly`` (e.g. a sidewalk or a crossing)."""
        self.lane_seq.append(())
        self.lane_start.append(np.zeros(1))
        self.free_poly.append(np.asarray(poly, dtype=np.float64))
        return len(self.lane_seq) - 1

    def pose(self, path: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, y and tangent heading ``[N, T]`` of bodies on ``path [N]`` at arc lengths ``s [N, T]``."""
        x, y, h = np.empty(s.shape), np.empty(s.shape), np.empty(s.shape)
        is_free = np.array([self.free_poly[p] is not None for p in path], bool)
        on_lanes = np.flatnonzero(~is_free)
        if len(on_lanes):
            lanes_of, starts_of = self._lane_tables()
            p = path[on_lanes]
            lanes, starts = lanes_of[p], starts_of[p]  # [N, K], [N, K]
            sl = s[on_lanes]
            k = np.maximum(np.sum(sl[..., None] >= starts[:, None, :], axis=-1) - 1, 0)
            row = np.arange(len(on_lanes))[:, None]
            packed = self._packed_lanes()
            x[on_lanes], y[on_lanes], h[on_lanes] = packed.pose(lanes[row, k], sl - starts[row, k])
        free = np.flatnonzero(is_free)
        if len(free):
            used = tuple(sorted(set(int(p) for p in path[free])))
            packed = self._memo.get(used)
            if packed is None:
                packed = self._memo[used] = PackedPolylines.from_list([self.free_poly[p] for p in used],
                                                                      self.extension, extend_start=True)
            where = {p: i for i, p in enumerate(used)}
            idx = np.array([where[int(p)] for p in path[free]])[:, None]
            x[free], y[free], h[free] = packed.pose(idx, s[free])
        return x, y, h

    def _packed_lanes(self) -> PackedPolylines:
        """The lane polylines packed once (they never change)."""
        packed = self._memo.get("lanes")
        if packed is None:
            packed = self._memo["lanes"] = PackedPolylines(self._lane_xy, self._lane_offsets, self.extension)
        return packed

    def _lane_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """``[P, K]`` lanes of every path (-1 padded; free paths empty) and where each starts
        (+inf padded); memoised until a path is added."""
        key = ("tables", len(self.lane_seq))
        hit = self._memo.get(key)
        if hit is None:
            hit = self._memo[key] = self._build_lane_tables()
        return hit

    def _build_lane_tables(self) -> tuple[np.ndarray, np.ndarray]:
        K = max(len(q) for q in self.lane_seq)
        lanes = np.full((len(self.lane_seq), K), -1, np.int64)
        starts = np.full((len(self.lane_seq), K), np.inf)
        for p, q in enumerate(self.lane_seq):
            lanes[p, :len(q)] = q
            starts[p, :len(q)] = self.lane_start[p][:len(q)]
        return lanes, starts
