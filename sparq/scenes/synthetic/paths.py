"""Agent paths: polylines with arc length, and where many agents are along them at many times.

Every simulated body follows a path: a vehicle the centerlines of a lane sequence, a pedestrian
a sidewalk or a crossing. Bodies sharing a path share one copy. All paths are packed into one
array so that positions and headings of all agents at all steps come from a single
``np.interp`` each (see :meth:`PathSet.pose`).
"""

from __future__ import annotations

import numpy as np

_JOIN_TOL = 1e-3  # m; consecutive lanes whose joint is closer than this share the point


class PathSet:
    """Distinct paths. Lane paths are deduplicated by their lane sequence.

    Each path is extended straight beyond its end (and, for free paths, before its start) by
    ``extension`` metres, so bodies that run past the map's end keep moving consistently.
    ``origin[p]`` is the arc length of the path's real start (0 for lane paths).
    """

    def __init__(self, lanes: list[np.ndarray], lane_length: np.ndarray, extension: float) -> None:
        self._lanes = lanes
        self._lane_length = lane_length
        self.extension = float(extension)
        self.polys: list[np.ndarray] = []
        self.origin: list[float] = []
        self.lane_seq: list[tuple[int, ...]] = []
        self.lane_start: list[np.ndarray] = []  # arc length where each lane of the sequence starts
        self._index: dict[tuple[int, ...], int] = {}

    def __len__(self) -> int:
        return len(self.polys)

    def lane_path(self, lanes: tuple[int, ...]) -> int:
        """Index of the path along ``lanes`` (created on first use)."""
        lanes = tuple(int(x) for x in lanes)
        if lanes in self._index:
            return self._index[lanes]
        parts = [self._lanes[lanes[0]]]
        for ln in lanes[1:]:
            p = self._lanes[ln]
            parts.append(p[1:] if np.linalg.norm(p[0] - parts[-1][-1]) < _JOIN_TOL else p)
        poly = np.concatenate(parts, axis=0)
        starts = np.concatenate([[0.0], np.cumsum(self._lane_length[list(lanes[:-1])])])
        idx = self._add(poly, 0.0, extend_start=False)
        self.lane_seq.append(lanes)
        self.lane_start.append(starts)
        self._index[lanes] = idx
        return idx

    def free_path(self, poly: np.ndarray) -> int:
        """Index of a new path along ``poly`` (extended at both ends), e.g. a sidewalk."""
        idx = self._add(np.asarray(poly, dtype=np.float64), self.extension, extend_start=True)
        self.lane_seq.append(())
        self.lane_start.append(np.zeros(0))
        return idx

    def _add(self, poly: np.ndarray, origin: float, extend_start: bool) -> int:
        d_end = poly[-1] - poly[-2]
        pts = [poly, (poly[-1] + d_end / np.linalg.norm(d_end) * self.extension)[None]]
        if extend_start:
            d0 = poly[1] - poly[0]
            pts.insert(0, (poly[0] - d0 / np.linalg.norm(d0) * self.extension)[None])
        self.polys.append(np.concatenate(pts, axis=0))
        self.origin.append(origin)
        return len(self.polys) - 1

    def length(self, p: int) -> float:
        """Length of path ``p`` from its real start to its real end (extensions excluded)."""
        seg = np.linalg.norm(np.diff(self.polys[p], axis=0), axis=1)
        return float(seg.sum() - self.extension - self.origin[p])

    def pack(self) -> PackedPaths:
        return PackedPaths(self.polys, np.asarray(self.origin))


class PackedPaths:
    """All paths concatenated on one arc-length axis (consecutive paths 1 m apart)."""

    def __init__(self, polys: list[np.ndarray], origin: np.ndarray) -> None:
        n = np.array([len(p) for p in polys])
        first = np.concatenate([[0], np.cumsum(n)[:-1]])
        last = first + n - 1
        xy = np.concatenate(polys, axis=0)
        d = np.diff(xy, axis=0)
        seg = np.sqrt(np.sum(d * d, axis=1))
        inner = np.ones(len(seg), bool)
        inner[last[:-1]] = False  # the joint between one path's end and the next one's start
        seg_gap = np.where(inner, seg, 1.0)
        cum = np.concatenate([[0.0], np.cumsum(seg_gap)])
        self.xy, self.s = xy, cum
        self.base = cum[first]
        self.lengths = cum[last] - self.base
        self.origin = origin
        # Tangent headings at segment midpoints, plus each path's ends (so interpolation never
        # mixes two paths), unwrapped along each path.
        h = np.arctan2(d[:, 1], d[:, 0])
        mids = 0.5 * (cum[1:] + cum[:-1])
        first_seg, last_seg = first, last - 1
        hs = np.concatenate([mids[inner], cum[first], cum[last]])
        hv = np.concatenate([h[inner], h[first_seg], h[last_seg]])
        order = np.argsort(hs, kind="stable")
        self.h_s, self.h = hs[order], np.unwrap(hv[order])

    def pose(self, path: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, y, tangent heading of bodies on ``path [N]`` at arc lengths ``s [N, T]`` (from the
        path's real start)."""
        g = self.base[path][:, None] + np.clip(s + self.origin[path][:, None], 0.0, self.lengths[path][:, None])
        x = np.interp(g, self.s, self.xy[:, 0])
        y = np.interp(g, self.s, self.xy[:, 1])
        h = np.interp(g, self.h_s, self.h)
        return x, y, h
