"""Vectorised look-ups of the reachability tables for every plan step (compiled, with plain
numpy references that the tests compare them with).

- :func:`frt_margins`: min over plan steps ``k = 1..K`` and the ego's covering circles of the
  signed distance from the circle's centre to the tube at ``t_k`` minus the circle's and the
  agent's radii (m). The plan points are moved into the reported pose's frame and divided by
  ``scale`` (the reported speed for FRT-3D's unit-speed table, 1 otherwise); the table's
  distance is multiplied by it back. Outside the grid the distance to the set's bounding box
  bounds the signed distance from below.
- :func:`game_margins`: min over plan steps of the game's value at the relative state of the
  agent's nominal future in the ego's frame (scaled by the total speed, linear between speed
  shares), minus the collision radius (m). Outside the grid ``|p| - (v_ego + v_agent) T`` bounds
  the value from below.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# Speeds (m/s) below which a table's scale is taken as this tiny number: keeps the division by
# the speed finite; the margins are then those of a standing agent to within 1e-5 m.
MIN_SCALE = 1e-6


@nb.njit(cache=True, inline="always")
def _bilinear(grid, k, u, w):
    i = min(int(u), grid.shape[1] - 2)
    j = min(int(w), grid.shape[2] - 2)
    fu = u - i
    fw = w - j
    return ((1 - fu) * ((1 - fw) * grid[k, i, j] + fw * grid[k, i, j + 1])
            + fu * ((1 - fw) * grid[k, i + 1, j] + fw * grid[k, i + 1, j + 1]))


@nb.njit(cache=True, inline="always")
def _shared_steps(ego, n):
    """Leading steps of plan ``n`` equal to plan ``n - 1``'s (a tree's plans share their prefix)."""
    if n == 0:
        return 0
    K1 = ego.shape[1]
    for k in range(K1):
        for c in range(ego.shape[2]):
            if ego[n, k, c] != ego[n - 1, k, c]:
                return k
    return K1


@nb.njit(cache=True, inline="always")
def _resume(ego, n, prefix, cap):
    """The first step of plan ``n`` to evaluate and its running min so far: the steps it shares
    with plan ``n - 1`` reuse that plan's running min ``prefix``."""
    shared = _shared_steps(ego, n)
    return max(shared, 1), (prefix[shared - 1] if shared > 1 else cap)


@nb.njit(cache=True)
def _frt_kernel(ego, offsets, radius, x0, y0, c0, s0, scale, sdf, lo, inv, bbox, cap, out):
    """``ego [N, K+1, 3]`` x, y, heading. Steps whose lower bound (distance of the ego's centre to
    the set's box, less the circles' reach) is at least ``cap`` or the plan's best so far are
    skipped; results above ``cap`` are ``cap``. Steps a plan shares with the previous plan reuse
    its per-step values."""
    N, K1 = ego.shape[0], ego.shape[1]
    nx, ny = sdf.shape[1], sdf.shape[2]
    inv_scale = 1.0 / scale
    reach = 0.0
    for c in range(offsets.shape[0]):
        reach = max(reach, abs(offsets[c]))
    prefix = np.empty(K1)  # running min over steps 1..k of the last plan that computed step k
    for n in range(N):
        first, best = _resume(ego, n, prefix, cap)
        for k in range(first, K1):
            px = ego[n, k, 0] - x0
            py = ego[n, k, 1] - y0
            qx = (c0 * px + s0 * py) * inv_scale
            qy = (-s0 * px + c0 * py) * inv_scale
            gx = max(bbox[k, 0] - qx, 0.0, qx - bbox[k, 1])
            gy = max(bbox[k, 2] - qy, 0.0, qy - bbox[k, 3])
            m_step = cap
            if math.sqrt(gx * gx + gy * gy) * scale - reach - radius[k] < cap:
                ch = math.cos(ego[n, k, 2])
                sh = math.sin(ego[n, k, 2])
                for c in range(offsets.shape[0]):
                    px = ego[n, k, 0] + offsets[c] * ch - x0
                    py = ego[n, k, 1] + offsets[c] * sh - y0
                    qx = (c0 * px + s0 * py) * inv_scale
                    qy = (-s0 * px + c0 * py) * inv_scale
                    u = (qx - lo[0]) * inv[0]
                    w = (qy - lo[1]) * inv[1]
                    if 0.0 <= u <= nx - 1 and 0.0 <= w <= ny - 1:
                        d = _bilinear(sdf, k, u, w)
                    else:
                        gx = max(bbox[k, 0] - qx, 0.0, qx - bbox[k, 1])
                        gy = max(bbox[k, 2] - qy, 0.0, qy - bbox[k, 3])
                        d = math.sqrt(gx * gx + gy * gy)
                    m_step = min(m_step, d * scale - radius[k])
            best = min(best, m_step)
            prefix[k] = best
        out[n] = best


def _circle_points(xy: np.ndarray, heading: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``[N, K+1, C, 2]`` centres of the ego's covering circles."""
    d = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return xy[:, :, None, :] + offsets[None, None, :, None] * d[:, :, None, :]


def frt_margins(xy: np.ndarray, heading: np.ndarray, offsets: np.ndarray, radius: float | np.ndarray,
                pose: np.ndarray, scale: float, table, cap: float = np.inf) -> np.ndarray:
    """``[N]`` margin of plans (centres ``xy [N, K+1, 2]``, ``heading [N, K+1]``) to an FRT table
    (:class:`~sparq.evaluation.baselines.tables.FrtTable`); ``pose`` = reported (x, y, heading);
    ``radius`` (m) is subtracted from every distance: a scalar or one value per step ``[K+1]``.
    Margins above ``cap`` are returned as ``cap`` (the steps that cannot go below it are skipped)."""
    out = np.empty(xy.shape[0])
    th = float(pose[2])
    ego = np.concatenate([np.asarray(xy, np.float64), np.asarray(heading, np.float64)[..., None]], axis=-1)
    radius = np.ascontiguousarray(np.broadcast_to(np.asarray(radius, np.float64), (ego.shape[1],)))
    _frt_kernel(ego, np.asarray(offsets, np.float64), radius, float(pose[0]), float(pose[1]),
                math.cos(th), math.sin(th), max(float(scale), MIN_SCALE), table.sdf, table.lo,
                1.0 / table.spacing, table.bbox, float(cap), out)
    return out


def frt_step_margins_reference(xy: np.ndarray, heading: np.ndarray, offsets: np.ndarray, radius: float | np.ndarray,
                               pose: np.ndarray, scale: float, table) -> np.ndarray:
    """Plain numpy version of :func:`frt_margins`, per step: ``[N, K]`` (steps 1..K)."""
    scale = max(float(scale), MIN_SCALE)
    pts = _circle_points(xy, heading, np.asarray(offsets, np.float64))[:, 1:] - pose[:2]  # [N, K, C, 2]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    q = np.stack([c * pts[..., 0] + s * pts[..., 1], -s * pts[..., 0] + c * pts[..., 1]], -1) / scale
    K = q.shape[1]
    g = (q - table.lo) / table.spacing  # fractional grid index
    nx, ny = table.sdf.shape[1:]
    inside = (g[..., 0] >= 0) & (g[..., 0] <= nx - 1) & (g[..., 1] >= 0) & (g[..., 1] <= ny - 1)
    i = np.clip(np.floor(g[..., 0]).astype(int), 0, nx - 2)
    j = np.clip(np.floor(g[..., 1]).astype(int), 0, ny - 2)
    fu, fw = g[..., 0] - i, g[..., 1] - j
    k = np.broadcast_to(np.arange(1, K + 1)[None, :, None], i.shape)
    f = table.sdf.astype(np.float64)
    val = ((1 - fu) * ((1 - fw) * f[k, i, j] + fw * f[k, i, j + 1])
           + fu * ((1 - fw) * f[k, i + 1, j] + fw * f[k, i + 1, j + 1]))
    b = table.bbox[1:][None, :, None, :]
    gx = np.maximum(np.maximum(b[..., 0] - q[..., 0], 0.0), q[..., 0] - b[..., 1])
    gy = np.maximum(np.maximum(b[..., 2] - q[..., 1], 0.0), q[..., 1] - b[..., 3])
    d = np.where(inside, val, np.hypot(gx, gy))
    r = np.broadcast_to(np.asarray(radius, np.float64), (K + 1,))[1:, None]  # per step
    return (d * scale - r).min(axis=2)


# ---------------------------------------------------------------------------------------------
@nb.njit(cache=True, inline="always")
def _trilinear(v, s, u, w, z, npsi):
    i = min(int(u), v.shape[1] - 2)
    j = min(int(w), v.shape[2] - 2)
    l0 = int(z)
    fu = u - i
    fw = w - j
    fz = z - l0
    l0 = l0 % npsi
    l1 = (l0 + 1) % npsi
    acc = 0.0
    for di, a in ((0, 1 - fu), (1, fu)):
        for dj, b in ((0, 1 - fw), (1, fw)):
            acc += a * b * ((1 - fz) * v[s, i + di, j + dj, l0] + fz * v[s, i + di, j + dj, l1])
    return acc


@nb.njit(cache=True)
def _game_kernel(ego, agent, v_agent, radius, value, lo, inv, shares, horizon, cap, out):
    """``ego [N, K+1, 4]``; steps whose lower bound ``|p| - (v_ego + v_agent) T - radius`` is at least
    ``cap`` are skipped (results above ``cap`` are ``cap``); shared plan prefixes are reused."""
    N, K1 = ego.shape[0], ego.shape[1]
    nx, ny, npsi = value.shape[1], value.shape[2], value.shape[3]
    S = shares.shape[0]
    two_pi = 2.0 * math.pi
    prefix = np.empty(K1)
    for n in range(N):
        first, best = _resume(ego, n, prefix, cap)
        for k in range(first, K1):
            ex, ey, eth, ev = ego[n, k, 0], ego[n, k, 1], ego[n, k, 2], max(ego[n, k, 3], 0.0)
            dx = agent[k - 1, 0] - ex
            dy = agent[k - 1, 1] - ey
            total = ev + v_agent
            dist = math.sqrt(dx * dx + dy * dy)
            if dist - total * horizon - radius < min(cap, best):
                c = math.cos(eth)
                s = math.sin(eth)
                px = c * dx + s * dy
                py = -s * dx + c * dy
                if total < 1e-6:
                    val = dist
                else:
                    qx = px / total
                    qy = py / total
                    u = (qx - lo[0]) * inv[0]
                    w = (qy - lo[1]) * inv[1]
                    if 0.0 <= u <= nx - 1 and 0.0 <= w <= ny - 1:
                        psi = (agent[k - 1, 2] - eth - lo[2]) % two_pi
                        z = psi * inv[2]
                        share = v_agent / total
                        m = 0
                        while m < S - 2 and shares[m + 1] < share:
                            m += 1
                        f = (share - shares[m]) / (shares[m + 1] - shares[m])
                        f = min(max(f, 0.0), 1.0)
                        val = ((1 - f) * _trilinear(value, m, u, w, z, npsi)
                               + f * _trilinear(value, m + 1, u, w, z, npsi))
                    else:
                        val = max(math.sqrt(qx * qx + qy * qy) - horizon, 0.0)
                    val *= total
                best = min(best, val - radius)
            prefix[k] = best
        out[n] = best


def game_margins(ego: np.ndarray, agent: np.ndarray, v_agent: float, radius: float, table,
                 cap: float = np.inf) -> np.ndarray:
    """``[N]`` min over plan steps 1..K of the game value minus ``radius``: ``ego [N, K+1, 4]``
    (x, y, heading, speed of the plans), ``agent [K, 3]`` (x, y, heading of the agent's nominal
    future at steps 1..K) at speed ``v_agent``. Margins above ``cap`` are returned as ``cap``."""
    out = np.empty(ego.shape[0])
    _game_kernel(np.ascontiguousarray(ego, np.float64), np.ascontiguousarray(agent, np.float64),
                 float(v_agent), float(radius), table.value, table.lo, 1.0 / table.spacing,
                 table.shares, float(table.horizon), float(cap), out)
    return out


def game_step_values_reference(ego: np.ndarray, agent: np.ndarray, v_agent: float, table) -> np.ndarray:
    """Plain numpy version of :func:`game_margins` without the radius, per step: ``[N, K]``."""
    e = ego[:, 1:]
    d = agent[None, :, :2] - e[..., :2]
    c, s = np.cos(e[..., 2]), np.sin(e[..., 2])
    p = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
    total = np.maximum(e[..., 3], 0.0) + v_agent
    tot = np.maximum(total, 1e-6)
    q = p / tot[..., None]
    nx, ny, npsi = table.value.shape[1:]
    g = (q - table.lo[:2]) / table.spacing[:2]
    inside = (g[..., 0] >= 0) & (g[..., 0] <= nx - 1) & (g[..., 1] >= 0) & (g[..., 1] <= ny - 1)
    z = np.mod(agent[None, :, 2] - e[..., 2] - table.lo[2], 2 * np.pi) / table.spacing[2]
    share = v_agent / tot
    m = np.clip(np.searchsorted(table.shares, share, side="left") - 1, 0, len(table.shares) - 2)
    f = np.clip((share - table.shares[m]) / (table.shares[m + 1] - table.shares[m]), 0.0, 1.0)
    i = np.clip(np.floor(g[..., 0]).astype(int), 0, nx - 2)
    j = np.clip(np.floor(g[..., 1]).astype(int), 0, ny - 2)
    l0 = np.floor(z).astype(int)
    fu, fw, fz = g[..., 0] - i, g[..., 1] - j, z - l0
    l0 = l0 % npsi
    l1 = (l0 + 1) % npsi
    V = table.value.astype(np.float64)

    def tri(sh):
        acc = 0.0
        for di, a in ((0, 1 - fu), (1, fu)):
            for dj, b in ((0, 1 - fw), (1, fw)):
                acc = acc + a * b * ((1 - fz) * V[sh, i + di, j + dj, l0] + fz * V[sh, i + di, j + dj, l1])
        return acc

    val = np.where(inside, (1 - f) * tri(m) + f * tri(m + 1),
                   np.maximum(np.hypot(q[..., 0], q[..., 1]) - table.horizon, 0.0)) * total
    return np.where(total < 1e-6, np.hypot(p[..., 0], p[..., 1]), val)


__all__ = ["frt_margins", "frt_step_margins_reference", "game_margins", "game_step_values_reference"]
