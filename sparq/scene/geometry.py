"""Map geometry that the planner, the rules and the scene sources share, vectorised over points.

- :func:`project_to_polyline` / :class:`PolylineIndex`: arc length ``s``, signed lateral offset
  ``d`` (positive to the left of the driving direction) and tangent heading of many points.
- :class:`LaneIndex`: which lane each of many points (with optional headings) lies on.
- :func:`route_polyline` / :func:`route_centerline`: the ego route's lanes joined into one polyline.
- :class:`DrivableArea`: membership and signed margin (m, positive inside) of the union of lane
  strips (:func:`lane_polygons`) and intersection areas, as a signed-distance raster over a
  rectangle; :func:`rasterize_rings` is its vectorised scanline fill.

Lane look-ups use ``scipy.spatial.cKDTree`` over the (<= 1 m spaced) centerline vertices;
polyline projection uses a compiled grid search (:mod:`sparq.scene.kernels`); the brute-force
:func:`project_to_polyline` is the plain reference the fast paths are tested against.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from sparq.scene.kernels import (
    MarginRaster, SegmentGrid, bilinear, fill_rings, lane_rings, mark_near_edges, nearest_segments,
    nearest_segments_brute, segment_grid, signed_margin,
)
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


def project_few_to_polyline(points: np.ndarray, poly: np.ndarray) -> Projection:
    """:func:`project_to_polyline` compiled (the same values, to the bit): for a few points on a
    long polyline, where the brute force's ``[M, P]`` temporaries cost more than the search and
    a :class:`PolylineIndex` more to build than it saves."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    poly = np.ascontiguousarray(poly, dtype=np.float64)
    if len(poly) < 2:
        raise ValueError(f"polyline needs at least 2 points, got {len(poly)}")
    seg, t, dist2, cross = nearest_segments_brute(np.ascontiguousarray(points[:, 0]),
                                                  np.ascontiguousarray(points[:, 1]), poly)
    return _projection_from(poly, cumulative_length(poly), points, seg, t, dist2, cross)


class PolylineIndex:
    """Fast projection onto one polyline, equal to the brute-force :func:`project_to_polyline`.

    The segments are bucketed on a uniform grid of ``cell`` m (grown where needed so that there
    are at most four cells per segment) and each point searches the cells in square rings around
    its own until no unseen segment can be nearer (:func:`sparq.scene.kernels.nearest_segments`):
    exact, with the brute force's tie rule (the lowest segment among equally near ones).
    """

    def __init__(self, poly: np.ndarray, cell: float = 2.0) -> None:
        self.poly = np.ascontiguousarray(poly, dtype=np.float64)
        if len(self.poly) < 2:
            raise ValueError(f"polyline needs at least 2 points, got {len(self.poly)}")
        if not cell > 0:
            raise ValueError(f"cell must be > 0 m, got {cell}")
        self.cum = cumulative_length(self.poly)
        self.length = float(self.cum[-1])
        # per segment, so that a projection gathers them instead of recomputing them per point
        self.segment_length = self.cum[1:] - self.cum[:-1]
        step = self.poly[1:] - self.poly[:-1]
        self.segment_heading = np.arctan2(step[:, 1], step[:, 0])
        a = (np.ascontiguousarray(self.poly[:-1, 0]), np.ascontiguousarray(self.poly[:-1, 1]))
        b = (np.ascontiguousarray(self.poly[1:, 0]), np.ascontiguousarray(self.poly[1:, 1]))
        lo, hi = self.poly.min(axis=0), self.poly.max(axis=0)
        ext = hi - lo
        cell = max(float(cell), float(np.sqrt(ext[0] * ext[1] / (4.0 * (len(self.poly) - 1)))))
        placement = (float(lo[0]), float(lo[1]), cell, int(ext[0] // cell) + 1, int(ext[1] // cell) + 1)
        #: the segments and their grid, as the compiled search takes them
        self.grid = SegmentGrid(*a, *b, *placement, *segment_grid(*a, *b, *placement))

    def project(self, points: np.ndarray) -> Projection:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        seg, t, d = self.foot(pts)
        return Projection(s=self.cum[seg] + t * self.segment_length[seg], d=d, heading=self.segment_heading[seg],
                          segment=seg, t=t)

    def foot(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Foot point of points ``[M, 2]``: segment index, position ``t`` on it in [0, 1] and the
        signed lateral offset (positive to the left), as :meth:`project` without the rest."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(pts).all():
            raise ValueError(f"points: {int((~np.isfinite(pts).all(axis=1)).sum())} of {len(pts)} are not finite")
        return nearest_segments(np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]), self.grid)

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


class MapWeakRef:
    """Holds a map weakly (``self.map``): derived structures are memoised per map in weak-keyed
    caches, and a strong reference from the cached value would keep every map alive."""

    _map_ref: weakref.ref

    def _hold(self, m: MapData) -> None:
        self._map_ref = weakref.ref(m)

    @property
    def map(self) -> MapData:
        m = self._map_ref()
        if m is None:
            raise ReferenceError(f"{type(self).__name__}: its map no longer exists (keep a reference to the map "
                                 "while using what was derived from it)")
        return m


class LaneIndex(MapWeakRef):
    """Vectorised lane look-up for many points at once over all lanes of a map."""

    def __init__(self, m: MapData, k: int = 12) -> None:
        self._hold(m)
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
               heading_weight: float = 5.0, require_inside: bool = True,
               projections_only: bool = False) -> LaneMatch:
        """Best lane per point: among the foot points on the lanes' segments near it (with
        ``require_inside`` none beyond a lane's ends; with ``projections_only`` also, only the
        point's projections: a foot clamped to an interior vertex counts only where the point
        lies in the wedge outside the corner there), within ``max_offset`` (default: half the lane
        width) and, when headings are given, within ``max_heading_error``, minimise
        ``|d| + heading_weight * |dheading|``."""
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
            first, last = self.lane_first[lane2], self.lane_last[lane2]
            before = (a_idx == first) & (t_raw < -1e-9)
            after = (b_idx == last) & (t_raw > 1 + 1e-9)
            ok &= ~before & ~after
        if projections_only:
            first, last = self.lane_first[lane2], self.lane_last[lane2]
            # A foot clamped to an interior vertex is the point's projection only in the wedge
            # outside the corner there (past the end of the segment before it, or before the
            # start of the segment after it); elsewhere the adjacent segment holds the projection.
            prev = xy[np.maximum(a_idx - 1, first)]
            nxt = xy[np.minimum(b_idx + 1, last)]
            not_past_prev = np.sum((pts[:, None, :] - A) * (A - prev), axis=-1) <= 0
            not_before_next = np.sum((pts[:, None, :] - B) * (nxt - B), axis=-1) >= 0
            clamped_off = ((t_raw < 0) & (a_idx > first) & not_past_prev) | (
                (t_raw > 1) & (b_idx < last) & not_before_next)
            ok &= ~clamped_off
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


class RoutePolyline(NamedTuple):
    """The route's lane centerlines joined into one polyline (see :func:`route_polyline`)."""

    points: np.ndarray  # [P, 2]
    counts: np.ndarray  # [R] vertices each route lane contributes
    joined: np.ndarray  # [R] bool: the lane's first vertex was dropped (it repeats the previous lane's last)

    @property
    def vertex_lanes(self) -> np.ndarray:
        """``[P]`` position in the route of the lane each vertex comes from."""
        return np.repeat(np.arange(len(self.counts)), self.counts)

    @property
    def first_vertex(self) -> np.ndarray:
        """``[R]`` index of each lane's first vertex (the shared joint where one was dropped)."""
        return np.cumsum(self.counts) - self.counts - self.joined

    @property
    def last_vertex(self) -> np.ndarray:
        """``[R]`` index of each lane's last vertex."""
        return np.cumsum(self.counts) - 1


def route_polyline(m: MapData, route: np.ndarray) -> RoutePolyline:
    """The route's lane centerlines joined into one polyline, a lane's first vertex dropped where
    it repeats the previous lane's last one (within 1e-6 m). An empty route gives no points."""
    parts, joined = [], []
    for lane in np.asarray(route, np.int64):
        p = np.asarray(m.lane(int(lane)))
        joined.append(bool(parts) and np.linalg.norm(parts[-1][-1] - p[0]) < 1e-6)
        parts.append(p[1:] if joined[-1] else p)
    points = np.concatenate(parts, axis=0) if parts else np.zeros((0, 2))
    return RoutePolyline(points, np.array([len(p) for p in parts], np.int64), np.array(joined, bool))


def route_centerline(m: MapData, route: np.ndarray) -> np.ndarray:
    """The route's lane centerlines joined into one polyline ``[P, 2]`` (duplicate joints dropped)."""
    if len(route) == 0:
        raise ValueError("route_centerline: empty route")
    return route_polyline(m, route).points


def lane_polygon(centerline: np.ndarray, width: float) -> np.ndarray:
    """Closed-ring-free polygon ``[2P, 2]`` of a lane strip (left boundary, then right reversed)."""
    c = np.asarray(centerline, dtype=np.float64)
    tang = np.gradient(c, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    left = c + normal * width / 2
    right = c - normal * width / 2
    return np.concatenate([left, right[::-1]], axis=0)


def lane_polygons(m: MapData) -> tuple[np.ndarray, np.ndarray]:
    """:func:`lane_polygon` of every lane of ``m`` at once: ring vertices ``[2 P, 2]`` (lane
    ``i``'s ring is ``xy[2 off[i]:2 off[i+1]]``, ``off = m.lane_offsets``) and ``2 off``."""
    off = np.asarray(m.lane_offsets, dtype=np.int64)
    ring = lane_rings(np.ascontiguousarray(m.lane_xy, dtype=np.float64), off,
                      np.ascontiguousarray(m.lane_width, dtype=np.float64))
    return ring, 2 * off


def rasterize_rings(xy: np.ndarray, offsets: np.ndarray, origin: np.ndarray, shape: tuple[int, int],
                    resolution: float, pad: float = 0.0) -> np.ndarray:
    """``[nx, ny]`` cells of a grid (cell ``(i, j)`` centred at ``origin + ((i, j) + 0.5) *
    resolution``) whose centre lies inside at least one ring (non-zero winding rule, so a
    self-overlapping ring counts its overlaps as inside) or within ``pad`` (m, >= 0) of one
    (:func:`sparq.scene.kernels.mark_near_edges`: the union grown by ``pad``, which closes the
    slivers narrower than ``2 pad`` between polygons meant to touch). Rings ``r`` are
    ``xy[offsets[r]:offsets[r+1]]``, implicitly closed.

    Scanline fill, one ring at a time (:func:`sparq.scene.kernels.fill_rings`): each edge is
    intersected with the grid's column lines ``x = x_i`` it spans (half-open, so shared vertices
    are counted once), the crossings are sorted by (column, y), and between consecutive crossings
    of a column where the ring's winding number is not zero the cells are marked.
    """
    nx, ny = int(shape[0]), int(shape[1])
    inside = np.zeros((nx, ny), bool)
    xy = np.asarray(xy, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.int64)
    sizes = np.diff(offsets)
    if nx == 0 or ny == 0 or len(xy) == 0:
        return inside
    ox, oy = float(origin[0]), float(origin[1])
    h = float(resolution)
    # Rings whose bounding box misses the grid cannot mark a cell.
    nonempty = np.flatnonzero(sizes >= 3)
    starts = offsets[nonempty]
    lo_x = np.minimum.reduceat(xy[:, 0], starts) if len(starts) else np.zeros(0)
    hi_x = np.maximum.reduceat(xy[:, 0], starts) if len(starts) else np.zeros(0)
    lo_y = np.minimum.reduceat(xy[:, 1], starts) if len(starts) else np.zeros(0)
    hi_y = np.maximum.reduceat(xy[:, 1], starts) if len(starts) else np.zeros(0)
    # (A box may also take in the vertices of dropped rings after it: harmless, it only grows.)
    pad = float(pad)
    if not (np.isfinite(pad) and pad >= 0):
        raise ValueError(f"rasterize_rings: pad must be a finite value >= 0 m, got {pad}")
    hit = (hi_x >= ox - pad) & (lo_x <= ox + nx * h + pad) & (hi_y >= oy - pad) & (lo_y <= oy + ny * h + pad)
    rings = nonempty[hit].astype(np.int64)
    if len(rings) == 0:
        return inside
    xy = np.ascontiguousarray(xy)
    inside = fill_rings(xy, offsets, rings, ox, oy, h, nx, ny)
    if pad > 0:
        mark_near_edges(inside, xy, offsets, rings, ox, oy, h, pad)
    return inside


def drivable_rings(m: MapData) -> tuple[np.ndarray, np.ndarray]:
    """The polygons whose union is the drivable area: every lane strip (:func:`lane_polygons`)
    and every area polygon of at least 3 vertices, as rings ``xy`` with ``offsets``."""
    lane_xy, lane_off = lane_polygons(m)
    area_off = np.asarray(m.area_offsets, dtype=np.int64)
    return (np.concatenate([lane_xy, np.asarray(m.area_xy, np.float64).reshape(-1, 2)]),
            np.concatenate([lane_off, lane_off[-1] + area_off[1:]]))


class DrivableArea:
    """Signed margin (m, positive inside) to the boundary of the drivable area.

    The drivable area is the union of lane strips (:func:`lane_polygon`: centerline +- width/2) and
    the map's extra areas (intersection boxes). It is rasterised over a rectangle: a cell is inside
    when its centre lies inside one of those polygons (:func:`rasterize_rings`, non-zero winding) or
    within ``pad`` of one (the union grown by ``pad``, so that the hairline slivers that chords of
    neighbouring strips leave between them are not off-road pinholes); the signed distance of each
    cell centre to the nearest cell of the other kind, less half a cell (the boundary lies between
    the two centres), is the cell's margin (two Euclidean distance transforms), clipped to
    ``+-clip``; :meth:`margin` interpolates it bilinearly and gives ``-clip`` outside the rectangle.
    The raster is the map's definition of the area for every consumer (fast and reference rules
    alike), so they agree exactly; its error against the exact polygons is below one cell. A cell's
    margin depends only on the map within ``clip`` of it, so rasters on the same grid
    (:meth:`covering` snaps to multiples of ``resolution``) agree wherever each lies at least
    ``clip`` + 2 cells inside its rectangle.

    ``radius`` is the half size of the rectangle around ``center``: one number (a square) or
    ``(rx, ry)``.
    """

    def __init__(self, m: MapData, center: np.ndarray = (0.0, 0.0), radius: float | tuple = 120.0,
                 resolution: float = 0.25, clip: float = 10.0, pad: float = 0.0) -> None:
        half = np.broadcast_to(np.asarray(radius, dtype=np.float64), (2,))
        origin = np.asarray(center, dtype=np.float64) - half
        shape = np.ceil(2 * half / float(resolution)).astype(np.int64)
        self._build(drivable_rings(m), origin, shape, resolution, clip, pad)

    @classmethod
    def from_rings(cls, rings: tuple[np.ndarray, np.ndarray], origin: np.ndarray, shape: np.ndarray,
                   resolution: float, clip: float, pad: float = 0.0) -> DrivableArea:
        """A raster of the drivable area given by its rings (:func:`drivable_rings`, computed once
        per map by a caller that builds many rasters of it): ``shape`` cells from ``origin``."""
        area = cls.__new__(cls)
        area._build(rings, np.asarray(origin, dtype=np.float64), np.asarray(shape, dtype=np.int64), resolution,
                    clip, pad)
        return area

    @classmethod
    def covering(cls, m: MapData, lo: np.ndarray, hi: np.ndarray, resolution: float,
                 clip: float, pad: float = 0.0) -> DrivableArea:
        """A raster whose rectangle covers ``[lo, hi]``, its cells on the global grid of pitch
        ``resolution`` (so that every such raster of the map has the same cells)."""
        h = float(resolution)
        origin = np.floor(np.asarray(lo, dtype=np.float64) / h) * h
        shape = np.maximum(np.ceil((np.asarray(hi, dtype=np.float64) - origin) / h), 1).astype(np.int64)
        area = cls.__new__(cls)
        area._build(drivable_rings(m), origin, shape, resolution, clip, pad)
        return area

    def _build(self, rings: tuple[np.ndarray, np.ndarray], origin: np.ndarray, shape: np.ndarray,
               resolution: float, clip: float, pad: float) -> None:
        self.resolution = float(resolution)
        self.pad = float(pad)
        self.clip = float(clip)
        self.origin = np.asarray(origin, dtype=np.float64)  # world coords of cell (0, 0)'s corner
        self.n = np.asarray(shape, dtype=np.int64)  # cells along x and y
        nx, ny = int(self.n[0]), int(self.n[1])
        xy, off = rings
        inside = rasterize_rings(xy, off, self.origin, (nx, ny), self.resolution, self.pad)
        self.inside = inside  # [ix, iy]
        # The margin raster with a border of -clip cells (bilinear look-ups never index out).
        padded = np.full((nx + 2, ny + 2), -self.clip)
        has_in, has_out = inside.any(), not inside.all()
        if has_in and has_out:
            # (d_in - 0.5) * resolution inside, (0.5 - d_out) * resolution outside, d_in / d_out the
            # exact Euclidean distances (in cells) to the nearest cell of the other kind
            padded[1:-1, 1:-1] = signed_margin(inside, self.resolution, self.clip)
        elif has_in:
            padded[1:-1, 1:-1] = self.clip
        #: the margin raster as the compiled look-ups take it
        self.raster = MarginRaster(padded, float(self.origin[0]), float(self.origin[1]), self.resolution, nx, ny,
                                   -self.clip)
        self.sdf = padded[1:-1, 1:-1]

    @property
    def lo(self) -> np.ndarray:
        """World coordinates of the rectangle's lower corner."""
        return self.origin

    @property
    def hi(self) -> np.ndarray:
        """World coordinates of the rectangle's upper corner."""
        return self.origin + self.n * self.resolution

    def margin(self, points: np.ndarray) -> np.ndarray:
        """Signed margin ``[...]`` for points ``[..., 2]``, clipped to +-clip."""
        p = np.asarray(points, dtype=np.float64)
        return self.margin_xy(p[..., 0], p[..., 1])

    def margin_xy(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """:meth:`margin` of points given as coordinate arrays ``x, y [...]``: bilinear in the
        cell-centre values (:func:`sparq.scene.kernels.bilinear`), ``-clip`` outside the rectangle."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        val = bilinear(self.raster, np.ascontiguousarray(x).ravel(), np.ascontiguousarray(y).ravel())
        return val.reshape(x.shape)
