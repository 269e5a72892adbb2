"""Compiled loops of the map geometry: exact nearest-segment search on a uniform grid, and the
bilinear look-up of a raster. Their plain counterparts are :func:`sparq.scene.geometry.project_to_polyline`
(brute force over every segment) and the numpy formulas they are tested against."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit


@njit(cache=True)
def nearest_segments_brute(px: np.ndarray, py: np.ndarray, poly: np.ndarray):
    """Every point ``(px[i], py[i])`` against every segment of ``poly [P, 2]``: the nearest
    segment (lowest index among equally near ones), the foot point's position ``t`` on it, its
    squared distance and the cross product of segment and point, each with the arithmetic of
    :func:`sparq.scene.geometry.project_to_polyline` (so the same values, to the bit)."""
    M, S = px.shape[0], poly.shape[0] - 1
    seg = np.zeros(M, np.int64)
    t_out, dist2, cross = np.zeros(M), np.zeros(M), np.zeros(M)
    for i in range(M):
        best = math.inf
        for j in range(S):
            ax, ay = poly[j, 0], poly[j, 1]
            abx, aby = poly[j + 1, 0] - ax, poly[j + 1, 1] - ay
            apx, apy = px[i] - ax, py[i] - ay
            t = (apx * abx + apy * aby) / max(abx * abx + aby * aby, 1e-12)
            t = min(max(t, 0.0), 1.0)
            dx, dy = px[i] - (ax + t * abx), py[i] - (ay + t * aby)
            d2 = dx * dx + dy * dy
            if d2 < best or j == 0:
                best = d2
                seg[i], t_out[i], dist2[i], cross[i] = j, t, d2, abx * apy - aby * apx
    return seg, t_out, dist2, cross


class SegmentGrid(NamedTuple):
    """A polyline's segments ``a -> b`` bucketed by the grid cells (``cell`` m, ``nx x ny`` from
    ``(x0, y0)``) their bounding boxes touch: CSR ``(start [nx * ny + 1], items)``, cell
    ``i * ny + j`` (:func:`segment_grid`). Built by :class:`sparq.scene.geometry.PolylineIndex`,
    searched by :func:`nearest_segments`."""

    ax: np.ndarray
    ay: np.ndarray
    bx: np.ndarray
    by: np.ndarray
    x0: float
    y0: float
    cell: float
    nx: int
    ny: int
    start: np.ndarray
    items: np.ndarray


class MarginRaster(NamedTuple):
    """Raster cells ``padded [nx + 2, ny + 2]`` (a one-cell border around ``nx x ny`` cells of
    size ``h`` from ``(ox, oy)``) and the value ``outside`` the ``nx x ny`` rectangle, as
    :func:`bilinear` reads them. Built by :class:`sparq.scene.geometry.DrivableArea`."""

    padded: np.ndarray
    ox: float
    oy: float
    h: float
    nx: int
    ny: int
    outside: float


@njit(cache=True, inline="always")
def wrap_angle_at(a: float) -> float:
    """:func:`sparq.scene.model.wrap_angle` of one angle: (-pi, pi] (numpy's floating remainder,
    the sign of the divisor)."""
    w = (a + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if w == -math.pi else w


@njit(cache=True)
def segment_grid(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray, x0: float, y0: float,
                 cell: float, nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Bucket segments ``a -> b`` by the grid cells (``cell`` m, ``nx x ny`` from ``(x0, y0)``)
    their bounding boxes touch: CSR ``(start [nx * ny + 1], items)``, cell ``i * ny + j``."""
    n = ax.shape[0]
    lo_i, hi_i = np.empty(n, np.int64), np.empty(n, np.int64)
    lo_j, hi_j = np.empty(n, np.int64), np.empty(n, np.int64)
    count = np.zeros(nx * ny + 1, np.int64)
    for s in range(n):
        lo_i[s] = max(int(math.floor((min(ax[s], bx[s]) - x0) / cell)), 0)
        hi_i[s] = min(int(math.floor((max(ax[s], bx[s]) - x0) / cell)), nx - 1)
        lo_j[s] = max(int(math.floor((min(ay[s], by[s]) - y0) / cell)), 0)
        hi_j[s] = min(int(math.floor((max(ay[s], by[s]) - y0) / cell)), ny - 1)
        for i in range(lo_i[s], hi_i[s] + 1):
            for j in range(lo_j[s], hi_j[s] + 1):
                count[i * ny + j + 1] += 1
    start = np.cumsum(count)
    items = np.empty(start[-1], np.int64)
    fill = start[:-1].copy()
    for s in range(n):
        for i in range(lo_i[s], hi_i[s] + 1):
            for j in range(lo_j[s], hi_j[s] + 1):
                c = i * ny + j
                items[fill[c]] = s
                fill[c] += 1
    return start, items


@njit(cache=True, inline="always")
def _segment_d2(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> tuple[float, float]:
    """Squared distance of a point to a segment and the foot's position ``t`` on it, computed as
    the brute-force projection does (so that ties resolve the same way)."""
    abx, aby = bx - ax, by - ay
    apx, apy = px - ax, py - ay
    L2 = max(abx * abx + aby * aby, 1e-12)
    t = min(max((apx * abx + apy * aby) / L2, 0.0), 1.0)
    ex, ey = px - (ax + t * abx), py - (ay + t * aby)
    return ex * ex + ey * ey, t


@njit(cache=True)
def _check_cell(c: int, px: float, py: float, g: SegmentGrid, best: float, best_s: int):
    for k in range(g.start[c], g.start[c + 1]):
        s = g.items[k]
        d2, _ = _segment_d2(px, py, g.ax[s], g.ay[s], g.bx[s], g.by[s])
        if d2 < best or (d2 == best and s < best_s):
            best, best_s = d2, s
    return best, best_s


@njit(cache=True)
def nearest_segments(px: np.ndarray, py: np.ndarray, g: SegmentGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Foot point of each point ``px, py [M]`` on the nearest segment of ``g`` (the lowest index among equally near
    ones, as the brute force): ``(segment, t, signed offset)``, positive to the left.

    Cells are searched in square rings around the point's cell until the best distance is
    below the distance from the point to the searched block's boundary (every segment not yet
    seen lies beyond it), so the result is exact."""
    ax, ay, bx, by, x0, y0, cell, nx, ny = g.ax, g.ay, g.bx, g.by, g.x0, g.y0, g.cell, g.nx, g.ny
    m = px.shape[0]
    seg = np.empty(m, np.int64)
    tt = np.empty(m)
    dd = np.empty(m)
    for q in range(m):
        x, y = px[q], py[q]
        gx, gy = (x - x0) / cell, (y - y0) / cell
        ci, cj = int(math.floor(gx)), int(math.floor(gy))
        fx, fy = gx - ci, gy - cj
        wall = min(min(fx, 1.0 - fx), min(fy, 1.0 - fy)) * cell  # to the point's own cell's walls
        # rings closer than the grid are empty
        r = max(max(-ci, ci - (nx - 1)), max(-cj, cj - (ny - 1)), 0)
        best, best_s = math.inf, -1
        while True:
            i_lo, i_hi = max(ci - r, 0), min(ci + r, nx - 1)
            if r == 0:
                best, best_s = _check_cell(ci * ny + cj, x, y, g, best, best_s)
            else:
                for j in (cj - r, cj + r):  # bottom and top rows
                    if 0 <= j < ny:
                        for i in range(i_lo, i_hi + 1):
                            best, best_s = _check_cell(i * ny + j, x, y, g, best, best_s)
                for i in (ci - r, ci + r):  # left and right columns, without the corners
                    if 0 <= i < nx:
                        for j in range(max(cj - r + 1, 0), min(cj + r - 1, ny - 1) + 1):
                            best, best_s = _check_cell(i * ny + j, x, y, g, best, best_s)
            reach = r * cell + wall
            if best_s >= 0 and best < reach * reach:
                break  # every segment not yet seen is at least `reach` away
            if ci - r <= 0 and ci + r >= nx - 1 and cj - r <= 0 and cj + r >= ny - 1:
                break  # the whole grid was searched
            r += 1
        d2, t = _segment_d2(x, y, ax[best_s], ay[best_s], bx[best_s], by[best_s])
        abx, aby = bx[best_s] - ax[best_s], by[best_s] - ay[best_s]
        cross = abx * (y - ay[best_s]) - aby * (x - ax[best_s])
        seg[q], tt[q] = best_s, t
        dd[q] = math.sqrt(d2) * (1.0 if cross >= 0 else -1.0)
    return seg, tt, dd


@njit(cache=True, inline="always")
def bilinear_at(r: MarginRaster, x: float, y: float) -> float:
    """:func:`bilinear` at one point."""
    padded, ox, oy, h, nx, ny = r.padded, r.ox, r.oy, r.h, r.nx, r.ny
    ux = (x - ox) / h
    uy = (y - oy) / h
    if not (ux == ux and uy == uy):
        return math.nan  # NaN in, NaN out (never an index from NaN)
    if ux < 0.0 or ux > nx or uy < 0.0 or uy > ny:
        return r.outside
    gx = min(max(ux + 0.5, 0.0), nx + 0.999)
    gy = min(max(uy + 0.5, 0.0), ny + 0.999)
    ix, iy = int(gx), int(gy)
    fx, fy = gx - ix, gy - iy
    s00, s01 = padded[ix, iy], padded[ix, iy + 1]
    s10, s11 = padded[ix + 1, iy], padded[ix + 1, iy + 1]
    v0 = s00 + fx * (s10 - s00)
    v1 = s01 + fx * (s11 - s01)
    return v0 + fy * (v1 - v0)


@njit(cache=True)
def bilinear(r: MarginRaster, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear look-up of the raster ``r`` in its cell centres at points ``x, y [M]``; points
    outside its ``nx x ny`` rectangle get ``r.outside``."""
    out = np.empty(x.shape[0])
    for k in range(x.shape[0]):
        out[k] = bilinear_at(r, x[k], y[k])
    return out




@njit(cache=True)
def _lower_envelope(f: np.ndarray, n: int, d: np.ndarray, v: np.ndarray, z: np.ndarray) -> None:
    """``d[q] = min_p (q - p)^2 + f[p]`` over ``q, p < n`` (Felzenszwalb & Huttenlocher's lower
    envelope of parabolas, linear time)."""
    k = 0
    v[0] = 0
    z[0] = -math.inf
    z[1] = math.inf
    for q in range(1, n):
        s = ((f[q] + q * q) - (f[v[k]] + v[k] * v[k])) / (2.0 * (q - v[k]))
        while s <= z[k]:
            k -= 1
            s = ((f[q] + q * q) - (f[v[k]] + v[k] * v[k])) / (2.0 * (q - v[k]))
        k += 1
        v[k] = q
        z[k] = s
        z[k + 1] = math.inf
    k = 0
    for q in range(n):
        while z[k + 1] < q:
            k += 1
        d[q] = (q - v[k]) * (q - v[k]) + f[v[k]]


@njit(cache=True)
def fill_rings(xy: np.ndarray, offsets: np.ndarray, rings: np.ndarray, ox: float, oy: float, h: float,
               nx: int, ny: int) -> np.ndarray:
    """``[nx, ny]`` cells whose centre lies inside at least one of ``rings`` (non-zero winding),
    ring ``r`` being ``xy[offsets[r]:offsets[r + 1]]``: the scanline fill of
    :func:`sparq.scene.geometry.rasterize_rings`, one ring at a time (same crossings, same spans)."""
    inside = np.zeros((nx, ny), np.bool_)
    width = ny + 1
    for r in rings:
        a0, n = offsets[r], offsets[r + 1] - offsets[r]
        total = 0
        for e in range(n):
            ax, bx = xy[a0 + e, 0], xy[a0 + (e + 1) % n, 0]
            fa = math.ceil((ax - ox) / h - 0.5)
            fb = math.ceil((bx - ox) / h - 0.5)
            total += int(min(max(max(fa, fb), 0), nx)) - int(min(max(min(fa, fb), 0), nx))
        if total == 0:
            continue
        keys = np.empty(total, np.int64)
        winds = np.empty(total, np.int64)
        k = 0
        for e in range(n):
            ax, ay = xy[a0 + e, 0], xy[a0 + e, 1]
            bx, by = xy[a0 + (e + 1) % n, 0], xy[a0 + (e + 1) % n, 1]
            fa = math.ceil((ax - ox) / h - 0.5)
            fb = math.ceil((bx - ox) / h - 0.5)
            i_lo = int(min(max(min(fa, fb), 0), nx))
            i_hi = int(min(max(max(fa, fb), 0), nx))
            dx, dy = bx - ax, by - ay
            for col in range(i_lo, i_hi):
                x_c = ox + (col + 0.5) * h
                y = ay + (x_c - ax) * (dy / dx)
                row = int(min(max(math.ceil((y - oy) / h - 0.5), 0), ny))  # first cell centre above y
                keys[k] = col * width + row
                winds[k] = 1 if dx > 0 else -1
                k += 1
        order = np.argsort(keys)
        w = 0
        for q in range(total - 1):  # a column's windings sum to zero: non-zero spans stay in it
            w += winds[order[q]]
            if w != 0:
                key0, key1 = keys[order[q]], keys[order[q + 1]]
                col = key0 // width
                for row in range(key0 - col * width, key1 - col * width):
                    inside[col, row] = True
    return inside



@njit(cache=True)
def mark_near_edges(inside: np.ndarray, xy: np.ndarray, offsets: np.ndarray, rings: np.ndarray, ox: float,
                    oy: float, h: float, pad: float) -> None:
    """Mark (in place) the cells of ``inside [nx, ny]`` whose centre lies within ``pad`` (m) of an
    edge of one of ``rings`` (as in :func:`fill_rings`). After :func:`fill_rings` the marked cells
    are exactly those whose centre lies within ``pad`` of the rings' union (a point outside the
    union that is near it is near one of its rings' edges): slivers narrower than ``2 pad``
    between polygons that should touch are closed. Only the cells next to each edge are visited."""
    nx, ny = inside.shape
    pad2 = pad * pad
    for r in rings:
        a0, n = offsets[r], offsets[r + 1] - offsets[r]
        for e in range(n):
            ax, ay = xy[a0 + e, 0], xy[a0 + e, 1]
            bx, by = xy[a0 + (e + 1) % n, 0], xy[a0 + (e + 1) % n, 1]
            dx, dy = bx - ax, by - ay
            L2 = dx * dx + dy * dy
            # columns whose centre lies within pad of the edge's x range
            c_lo = max(int(math.ceil((min(ax, bx) - pad - ox) / h - 0.5)), 0)
            c_hi = min(int(math.floor((max(ax, bx) + pad - ox) / h - 0.5)), nx - 1)
            for col in range(c_lo, c_hi + 1):
                x_c = ox + (col + 0.5) * h
                # the edge's y range over the slab |x - x_c| <= pad
                if abs(dx) > 1e-12:
                    t0 = (x_c - pad - ax) / dx
                    t1 = (x_c + pad - ax) / dx
                    t_lo, t_hi = max(min(t0, t1), 0.0), min(max(t0, t1), 1.0)
                else:
                    t_lo, t_hi = 0.0, 1.0
                if t_lo > t_hi:
                    continue
                y0, y1 = ay + t_lo * dy, ay + t_hi * dy
                r_lo = max(int(math.ceil((min(y0, y1) - pad - oy) / h - 0.5)), 0)
                r_hi = min(int(math.floor((max(y0, y1) + pad - oy) / h - 0.5)), ny - 1)
                for row in range(r_lo, r_hi + 1):
                    if inside[col, row]:
                        continue
                    y_c = oy + (row + 0.5) * h
                    px, py = x_c - ax, y_c - ay
                    t = 0.0 if L2 == 0.0 else min(max((px * dx + py * dy) / L2, 0.0), 1.0)
                    gx, gy = px - t * dx, py - t * dy
                    if gx * gx + gy * gy <= pad2:
                        inside[col, row] = True


_BLOCK = 8  # columns gathered together for the strided pass (one cache line of float64)


@njit(cache=True)
def signed_margin(inside: np.ndarray, resolution: float, clip: float) -> np.ndarray:
    """``[nx, ny]`` signed distance (m) of every cell centre to the boundary between inside and
    outside cells, clipped to ``+-clip``: ``(d_in - 0.5) * resolution`` inside and ``(0.5 - d_out)
    * resolution`` outside, ``d_in`` / ``d_out`` the exact Euclidean distances (in cells) to the
    nearest cell of the other kind, as ``scipy.ndimage.distance_transform_edt`` gives them: along
    y by two scans, then along x by the lower envelope of parabolas (Felzenszwalb & Huttenlocher),
    both transforms in one pass. The mask must hold both kinds.

    Distances are capped at ``cap`` cells, beyond which every margin is clipped (a capped value
    can only stand for a true distance that is at least as large), so that a row with no boundary
    within ``cap`` cells is saturated without its envelope, and each transform's envelope is
    built only for rows that hold cells of its kind."""
    nx, ny = inside.shape
    cap = math.ceil(clip / resolution + 0.5) + 1.0
    cap2 = cap * cap
    g_in = np.empty((nx, ny))  # squared distance along y to the nearest outside cell (capped)
    g_out = np.empty((nx, ny))  # ... to the nearest inside cell
    for i in range(nx):
        r_in, r_out = cap, cap
        for j in range(ny):
            if inside[i, j]:
                r_in, r_out = min(r_in + 1.0, cap), 0.0
            else:
                r_in, r_out = 0.0, min(r_out + 1.0, cap)
            g_in[i, j], g_out[i, j] = r_in, r_out
        r_in, r_out = cap, cap
        for j in range(ny - 1, -1, -1):
            if inside[i, j]:
                r_in, r_out = min(r_in + 1.0, cap), 0.0
            else:
                r_in, r_out = 0.0, min(r_out + 1.0, cap)
            a = min(g_in[i, j], r_in)
            b = min(g_out[i, j], r_out)
            g_in[i, j] = a * a
            g_out[i, j] = b * b
    out = np.empty((nx, ny))
    f_in, f_out = np.empty((_BLOCK, nx)), np.empty((_BLOCK, nx))
    m_in = np.empty((_BLOCK, nx), np.bool_)
    d_in, d_out = np.empty(nx), np.empty(nx)
    v, z = np.empty(nx, np.int64), np.empty(nx + 1)
    for j0 in range(0, ny, _BLOCK):
        nb = min(_BLOCK, ny - j0)
        for i in range(nx):  # gather a block of columns (contiguous in j)
            for b in range(nb):
                f_in[b, i] = g_in[i, j0 + b]
                f_out[b, i] = g_out[i, j0 + b]
                m_in[b, i] = inside[i, j0 + b]
        for b in range(nb):
            # a transform's envelope matters where the row holds cells of its kind and some
            # parabola of the row (any cell's) lies below the cap
            has_in, has_out, low_in, low_out = False, False, False, False
            for i in range(nx):
                if m_in[b, i]:
                    has_in = True
                else:
                    has_out = True
                low_in = low_in or f_in[b, i] < cap2
                low_out = low_out or f_out[b, i] < cap2
            near_in, near_out = has_in and low_in, has_out and low_out
            if near_in:
                _lower_envelope(f_in[b], nx, d_in, v, z)
            if near_out:
                _lower_envelope(f_out[b], nx, d_out, v, z)
            for i in range(nx):
                if m_in[b, i]:
                    m = (math.sqrt(d_in[i]) - 0.5) * resolution if near_in else clip
                else:
                    m = (0.5 - math.sqrt(d_out[i])) * resolution if near_out else -clip
                f_in[b, i] = min(max(m, -clip), clip)
        for i in range(nx):
            for b in range(nb):
                out[i, j0 + b] = f_in[b, i]
    return out




@njit(cache=True)
def lane_rings(c: np.ndarray, off: np.ndarray, width: np.ndarray) -> np.ndarray:
    """``[2 P, 2]`` ring vertices of every lane strip (centerline ``c [P, 2]`` +- half the lane's
    width along the normal; lane ``i``'s ring is ``[2 off[i], 2 off[i+1])``: left boundary
    forwards, right boundary backwards), with the tangents of ``np.gradient`` within each lane:
    the formulas of :func:`sparq.scene.geometry.lane_polygon`."""
    ring = np.empty((2 * c.shape[0], 2))
    for lane in range(off.shape[0] - 1):
        a, b = off[lane], off[lane + 1]
        for k in range(a, b):
            if k == a:
                tx, ty = c[k + 1, 0] - c[k, 0], c[k + 1, 1] - c[k, 1]
            elif k == b - 1:
                tx, ty = c[k, 0] - c[k - 1, 0], c[k, 1] - c[k - 1, 1]
            else:
                tx, ty = (c[k + 1, 0] - c[k - 1, 0]) / 2.0, (c[k + 1, 1] - c[k - 1, 1]) / 2.0
            norm = max(math.sqrt(tx * tx + ty * ty), 1e-12)
            tx, ty = tx / norm, ty / norm
            hx, hy = (-ty * width[lane]) / 2, (tx * width[lane]) / 2
            ring[k + a, 0], ring[k + a, 1] = c[k, 0] + hx, c[k, 1] + hy
            ring[2 * b - 1 - k + a, 0], ring[2 * b - 1 - k + a, 1] = c[k, 0] - hx, c[k, 1] - hy
    return ring
