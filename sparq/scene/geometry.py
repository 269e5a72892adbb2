"""Map geometry that the planner, the rules and the scene sources share, vectorised over points.

- :func:`project_to_polyline` / :class:`PolylineIndex`: arc length ``s``, signed lateral offset
  ``d`` (positive to the left of the driving direction) and tangent heading of many points.
- :class:`LaneIndex`: which lane each of many points (with optional headings) lies on.
- :func:`route_centerline`: the ego route's lanes joined into one polyline.
- :class:`DrivableArea`: membership and signed margin (m, positive inside) of the union of lane
  strips and intersection areas, as a signed-distance raster around a centre.

Spatial look-ups use ``scipy.spatial.cKDTree`` over the (<= 1 m spaced) polyline vertices; the
brute-force :func:`project_to_polyline` is the plain reference the fast paths are tested against.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely
from scipy import ndimage
from scipy.spatial import cKDTree

from sparq.scene.model import NO_LANE, MapData, wrap_angle


@dataclass(frozen=True)
class Projection:
    """Projection of points onto a polyline: all arrays ``[M]``."""

    s: np.ndarray  # arc length of the foot point from the polyline start (m)
    d: np.ndarray  # signed lateral offset, positive to the left (m)
    heading: np.ndarray  # tangent heading at the foot point (rad)
    segment: np.ndarray  # index of the segment holding the foot point
    t: np.ndarray  # position along that segment in [0, 1]


def cumulative_length(poly: np.ndarray) -> np.ndarray:
    """``[P]`` arc length at each vertex of ``poly`` ``[P, 2]``."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample_polyline(poly: np.ndarray, spacing: float) -> np.ndarray:
    """Resample to (at most) ``spacing`` m between consecutive vertices, keeping both ends."""
    poly = np.asarray(poly, dtype=np.float64)
    s = cumulative_length(poly)
    keep = np.concatenate([[True], np.diff(s) > 1e-9])
    poly, s = poly[keep], s[keep]
    if len(poly) < 2:
        return poly
    n = max(int(np.ceil(s[-1] / spacing)), 1) + 1
    si = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(si, s, poly[:, 0]), np.interp(si, s, poly[:, 1])], axis=1)


def _project_on_segments(points: np.ndarray, a: np.ndarray, b: np.ndarray):
    """Foot point of ``points[..., 2]`` on segments ``a -> b`` (broadcast). Returns t, dist2, cross."""
    ab = b - a
    ap = points - a
    L2 = np.maximum(np.sum(ab * ab, axis=-1), 1e-12)
    t = np.clip(np.sum(ap * ab, axis=-1) / L2, 0.0, 1.0)
    foot = a + t[..., None] * ab
    diff = points - foot
    dist2 = np.sum(diff * diff, axis=-1)
    cross = ab[..., 0] * ap[..., 1] - ab[..., 1] * ap[..., 0]
    return t, dist2, cross


def _projection_from(poly: np.ndarray, cum: np.ndarray, points: np.ndarray, seg: np.ndarray,
                     t: np.ndarray, dist2: np.ndarray, cross: np.ndarray) -> Projection:
    a, b = poly[seg], poly[seg + 1]
    seg_len = cum[seg + 1] - cum[seg]
    heading = np.arctan2(b[:, 1] - a[:, 1], b[:, 0] - a[:, 0])
    d = np.sqrt(dist2) * np.where(cross >= 0, 1.0, -1.0)
    return Projection(s=cum[seg] + t * seg_len, d=d, heading=heading, segment=seg, t=t)


def project_to_polyline(points: np.ndarray, poly: np.ndarray) -> Projection:
    """Reference projection: every point against every segment (O(M x P))."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    poly = np.asarray(poly, dtype=np.float64)
    t, dist2, cross = _project_on_segments(points[:, None, :], poly[None, :-1], poly[None, 1:])
    seg = np.argmin(dist2, axis=1)
    idx = np.arange(len(points))
    return _projection_from(poly, cumulative_length(poly), points, seg, t[idx, seg], dist2[idx, seg],
                            cross[idx, seg])


class PolylineIndex:
    """Fast projection onto one densely sampled polyline (KD-tree over its vertices).

    The foot point is searched on the segments adjacent to the ``k`` nearest vertices, which is
    exact for polylines sampled densely relative to their curvature (lanes, routes).
    """

    def __init__(self, poly: np.ndarray, k: int = 3) -> None:
        self.poly = np.asarray(poly, dtype=np.float64)
        if len(self.poly) < 2:
            raise ValueError(f"polyline needs at least 2 points, got {len(self.poly)}")
        self.cum = cumulative_length(self.poly)
        self.length = float(self.cum[-1])
        self.tree = cKDTree(self.poly)
        self.k = min(k, len(self.poly))

    def project(self, points: np.ndarray) -> Projection:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        _, vi = self.tree.query(pts, k=self.k)
        vi = vi.reshape(len(pts), -1)
        nseg = len(self.poly) - 1
        seg = np.concatenate([np.clip(vi - 1, 0, nseg - 1), np.clip(vi, 0, nseg - 1)], axis=1)  # [M, 2k]
        t, dist2, cross = _project_on_segments(pts[:, None, :], self.poly[seg], self.poly[seg + 1])
        j = np.argmin(dist2, axis=1)
        idx = np.arange(len(pts))
        return _projection_from(self.poly, self.cum, pts, seg[idx, j], t[idx, j], dist2[idx, j],
                                cross[idx, j])

    def interpolate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points ``[M, 2]`` and tangent headings ``[M]`` at arc lengths ``s`` (clamped)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        seg = np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.poly) - 2)
        a, b = self.poly[seg], self.poly[seg + 1]
        L = np.maximum(self.cum[seg + 1] - self.cum[seg], 1e-12)
        t = ((s - self.cum[seg]) / L)[..., None]
        heading = np.arctan2(b[..., 1] - a[..., 1], b[..., 0] - a[..., 0])
        return a + t * (b - a), heading


@dataclass(frozen=True)
class LaneMatch:
    """Result of :meth:`LaneIndex.lookup`, arrays ``[M]``; ``lane == -1`` where no lane matched."""

    lane: np.ndarray
    s: np.ndarray
    d: np.ndarray
    heading: np.ndarray  # lane tangent heading at the foot point
    heading_error: np.ndarray  # |wrap(point heading - lane heading)| (0 when no heading given)


class LaneIndex:
    """Vectorised lane look-up for many points at once over all lanes of a map."""

    def __init__(self, m: MapData, k: int = 12) -> None:
        self.map = m
        self.k = min(k, len(m.lane_xy))
        self.tree = cKDTree(m.lane_xy)
        self.vertex_lane = m.lane_index
        off = m.lane_offsets
        # Local arc length of each vertex within its lane.
        seg = np.linalg.norm(np.diff(m.lane_xy, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        self.vertex_s = cum - cum[off[:-1]][self.vertex_lane]
        self.lane_length = self.vertex_s[off[1:] - 1]
        self.lane_first = off[:-1]
        self.lane_last = off[1:] - 1

    def lookup(self, points: np.ndarray, headings: np.ndarray | None = None, *,
               max_offset: float | None = None, max_heading_error: float = np.pi / 4,
               heading_weight: float = 5.0, require_inside: bool = True) -> LaneMatch:
        """Best lane per point: among lanes whose foot point lies inside the lane (not beyond
        its ends), within ``max_offset`` (default: half the lane width) and, when headings are
        given, within ``max_heading_error``, minimise ``|d| + heading_weight * |dheading|``."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        M = len(pts)
        if M == 0:
            z = np.zeros(0)
            return LaneMatch(np.zeros(0, np.int64), z, z, z, z)
        _, vi = self.tree.query(pts, k=self.k)
        vi = vi.reshape(M, -1)
        lane = self.vertex_lane[vi]  # [M, k]
        first, last = self.lane_first[lane], self.lane_last[lane]
        # Two candidate segments per vertex, kept inside the vertex's lane.
        a_idx = np.concatenate([np.maximum(vi - 1, first), vi], axis=1)
        b_idx = np.concatenate([vi, np.minimum(vi + 1, last)], axis=1)
        lane2 = np.concatenate([lane, lane], axis=1)
        degenerate = a_idx == b_idx
        a_idx = np.where(degenerate & (a_idx > self.lane_first[lane2]), a_idx - 1, a_idx)
        b_idx = np.where(degenerate & (a_idx == b_idx), b_idx + 1, b_idx)
        xy = self.map.lane_xy
        A, B = xy[a_idx], xy[b_idx]
        ab = B - A
        ap = pts[:, None, :] - A
        L2 = np.maximum(np.sum(ab * ab, axis=-1), 1e-12)
        t_raw = np.sum(ap * ab, axis=-1) / L2
        t = np.clip(t_raw, 0.0, 1.0)
        diff = ap - t[..., None] * ab
        dist = np.sqrt(np.sum(diff * diff, axis=-1))
        cross = ab[..., 0] * ap[..., 1] - ab[..., 1] * ap[..., 0]
        d = dist * np.where(cross >= 0, 1.0, -1.0)
        seg_heading = np.arctan2(ab[..., 1], ab[..., 0])
        s = self.vertex_s[a_idx] + t * np.sqrt(L2)
        ok = np.ones_like(dist, dtype=bool)
        if require_inside:
            before = (a_idx == self.lane_first[lane2]) & (t_raw < -1e-9)
            after = (b_idx == self.lane_last[lane2]) & (t_raw > 1 + 1e-9)
            ok &= ~before & ~after
        limit = self.map.lane_width[lane2] / 2 if max_offset is None else max_offset
        ok &= dist <= limit
        if headings is not None:
            herr = np.abs(wrap_angle(np.asarray(headings, dtype=np.float64).reshape(-1)[:, None] - seg_heading))
            ok &= herr <= max_heading_error
        else:
            herr = np.zeros_like(dist)
        cost = np.where(ok, dist + heading_weight * herr, np.inf)
        j = np.argmin(cost, axis=1)
        idx = np.arange(M)
        found = np.isfinite(cost[idx, j])
        return LaneMatch(
            lane=np.where(found, lane2[idx, j], NO_LANE).astype(np.int64),
            s=np.where(found, s[idx, j], np.nan), d=np.where(found, d[idx, j], np.nan),
            heading=np.where(found, seg_heading[idx, j], np.nan),
            heading_error=np.where(found, herr[idx, j], np.nan))


def route_centerline(m: MapData, route: np.ndarray) -> np.ndarray:
    """The route's lane centerlines joined into one polyline ``[P, 2]`` (duplicate joints dropped)."""
    parts = []
    for i, lane in enumerate(np.asarray(route)):
        p = m.lane(int(lane))
        if parts and np.linalg.norm(parts[-1][-1] - p[0]) < 1e-6:
            p = p[1:]
        parts.append(p)
    if not parts:
        raise ValueError("route_centerline: empty route")
    return np.concatenate(parts, axis=0)


def lane_polygon(centerline: np.ndarray, width: float) -> np.ndarray:
    """Closed-ring-free polygon ``[2P, 2]`` of a lane strip (left boundary, then right reversed)."""
    c = np.asarray(centerline, dtype=np.float64)
    tang = np.gradient(c, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    left = c + normal * width / 2
    right = c - normal * width / 2
    return np.concatenate([left, right[::-1]], axis=0)


class DrivableArea:
    """Signed margin (m, positive inside) to the boundary of the drivable area.

    The drivable area is the union of lane strips (centerline +- width/2) and the map's extra
    areas (intersection boxes). It is rasterised (cell centres tested with shapely) at ``resolution`` over a square of half-size
    ``radius`` around ``center`` and turned into a signed-distance field (Euclidean distance
    transform); :meth:`margin` interpolates it bilinearly. Points outside the raster count as
    off-road by ``-clip``. The raster is the map's definition of the area for every consumer
    (fast and reference rules alike), so they agree exactly; its error against the exact
    polygon is below one cell.
    """

    def __init__(self, m: MapData, center: np.ndarray = (0.0, 0.0), radius: float = 120.0,
                 resolution: float = 0.25, clip: float = 10.0) -> None:
        self.resolution = float(resolution)
        self.clip = float(clip)
        n = int(np.ceil(2 * radius / resolution))
        self.n = n
        self.origin = np.asarray(center, dtype=np.float64) - radius  # world coords of cell (0,0) corner
        centres = self.origin[0] + (np.arange(n) + 0.5) * self.resolution, \
            self.origin[1] + (np.arange(n) + 0.5) * self.resolution
        inside = np.zeros((n, n), dtype=bool)  # [ix, iy]
        polys = [lane_polygon(m.lane(i), m.lane_width[i]) for i in range(m.num_lanes)]
        polys += [p for p in m.polylines("area") if len(p) >= 3]
        for ring in polys:
            lo = np.searchsorted(centres[0], ring[:, 0].min()), np.searchsorted(centres[1], ring[:, 1].min())
            hi = np.searchsorted(centres[0], ring[:, 0].max()), np.searchsorted(centres[1], ring[:, 1].max())
            if hi[0] <= lo[0] or hi[1] <= lo[1]:
                continue
            poly = shapely.Polygon(ring)
            if not poly.is_valid:
                poly = shapely.make_valid(poly)
            shapely.prepare(poly)
            gx, gy = np.meshgrid(centres[0][lo[0]:hi[0]], centres[1][lo[1]:hi[1]], indexing="ij")
            inside[lo[0]:hi[0], lo[1]:hi[1]] |= shapely.intersects_xy(poly, gx, gy)
        self.inside = inside
        d_in = ndimage.distance_transform_edt(inside) if inside.any() else np.zeros(inside.shape)
        d_out = ndimage.distance_transform_edt(~inside) if (~inside).any() else np.zeros(inside.shape)
        # Boundary lies half a cell between an inside and an outside pixel centre.
        sdf = np.where(inside, d_in - 0.5, -(d_out - 0.5)) * self.resolution
        self.sdf = np.clip(sdf, -self.clip, self.clip)

    @cached_property
    def _padded(self) -> np.ndarray:
        return np.pad(self.sdf, 1, constant_values=-self.clip)

    def margin(self, points: np.ndarray) -> np.ndarray:
        """Signed margin ``[...]`` for points ``[..., 2]``, clipped to +-clip."""
        p = np.asarray(points, dtype=np.float64)
        g = (p - self.origin) / self.resolution - 0.5 + 1.0  # +1 for the padding
        g = np.clip(g, 0.0, self.n + 0.999)
        i0 = np.floor(g).astype(np.int64)
        f = g - i0
        i1 = np.minimum(i0 + 1, self.n + 1)
        S = self._padded
        x0, y0, x1, y1 = i0[..., 0], i0[..., 1], i1[..., 0], i1[..., 1]
        fx, fy = f[..., 0], f[..., 1]
        val = ((S[x0, y0] * (1 - fx) + S[x1, y0] * fx) * (1 - fy)
               + (S[x0, y1] * (1 - fx) + S[x1, y1] * fx) * fy)
        rel = (p - self.origin) / (self.n * self.resolution)
        outside = np.any((rel < 0.0) | (rel > 1.0), axis=-1)
        return np.where(outside, -self.clip, val)

    def contains(self, points: np.ndarray) -> np.ndarray:
        return self.margin(points) > 0
