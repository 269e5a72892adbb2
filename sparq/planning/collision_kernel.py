"""Compiled per-pair collision robustness (the fast path of :func:`sparq.planning.rules.collision_per_agent`).

One (plan, agent) pair at a time, over the steps in order, with early exits that never change the
result (:mod:`sparq.planning.reference` is the same definition with plain loops):

- a step whose centre distance minus both circumradii (a lower bound on the box distance) is
  above the best value known for the pair (or above ``clip``) cannot be the pair's minimum and,
  being positive, cannot be a contact: it is skipped;
- the plain minimum first evaluates the step of smallest lower bound (usually the minimum), so
  that most other steps are then skipped;
- the shared prefix of a tree's plans (:class:`~sparq.planning.rules.EgoFootprints`) is
  evaluated once per group of plans, each plan continuing from the group's state (best value,
  contact seen, first contact from behind).

The box distance is exact: the separating-axis value when the boxes overlap (the penetration
depth), else the smallest distance of a corner of either box to the other box.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from sparq.scene.kernels import wrap_angle_at

# pair states after a range of steps
NO_CONTACT, CONTACT, REAR_END = 0, 1, 2


class EgoBoxes(NamedTuple):
    """The plans' footprints ``[N, T]`` (centres ``xy [N, T, 2]``, heading and its cosine and
    sine, half length and width) and their shared prefix: plans of group ``g`` share steps
    ``[0, split)`` with plan ``reps[g]`` (built by :meth:`sparq.planning.rules.EgoFootprints.boxes`)."""

    xy: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    heading: np.ndarray
    half_length: float
    half_width: float
    split: int
    group: np.ndarray
    reps: np.ndarray


class AgentBoxes(NamedTuple):
    """The agents' predicted boxes ``[S, T]`` (likewise), their half dims ``[S]`` and ``reach [S]``,
    both boxes' circumradii summed."""

    xy: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    heading: np.ndarray
    half_length: np.ndarray
    half_width: np.ndarray
    reach: np.ndarray


class CollisionSettings(NamedTuple):
    """``clip``, the pruning ``slack`` and the first-contact (rear-end) rule
    (``conf/planner/rules.yaml``)."""

    clip: float
    slack: float
    ignore_rear_end: bool
    rear_diff: float
    rear_lateral: float


@njit(cache=True, inline="always")
def _box_distance(u: float, v: float, ub: float, vb: float, cr: float, sr: float,
                  hl: float, hw: float, ql: float, qw: float) -> float:
    """Signed distance of box A (half dims hl, hw) and box B (ql, qw), given B's centre in A's
    frame (u, v), A's centre in B's frame (-ub, -vb) and B's heading relative to A (cr, sr)."""
    acr, asr = abs(cr), abs(sr)
    sx = abs(u) - hl - (ql * acr + qw * asr)
    sy = abs(v) - hw - (ql * asr + qw * acr)
    sxb = abs(ub) - ql - (hl * acr + hw * asr)
    syb = abs(vb) - qw - (hl * asr + hw * acr)
    sep = max(max(sx, sy), max(sxb, syb))
    if sep <= 0.0:
        return sep
    best = math.inf
    for i in range(4):
        s1 = 1.0 if i < 2 else -1.0
        s2 = 1.0 if i % 2 == 0 else -1.0
        # B's corner in A's frame, distance to A's box
        gx = max(abs(u + s1 * (ql * cr) - s2 * (qw * sr)) - hl, 0.0)
        gy = max(abs(v + s1 * (ql * sr) + s2 * (qw * cr)) - hw, 0.0)
        best = min(best, gx * gx + gy * gy)
        # A's corner in B's frame (A's centre there is (-ub, -vb), relative heading -theta)
        gx = max(abs(s1 * (hl * cr) + s2 * (hw * sr) - ub) - ql, 0.0)
        gy = max(abs(s2 * (hw * cr) - s1 * (hl * sr) - vb) - qw, 0.0)
        best = min(best, gx * gx + gy * gy)
    return math.sqrt(best)


@njit(cache=True, inline="always")
def _relative_distance(ex: float, ey: float, c: float, s: float, ax: float, ay: float, cq: float, sq: float,
                       hl: float, hw: float, ql: float, qw: float) -> float:
    dx, dy = ax - ex, ay - ey
    return _box_distance(c * dx + s * dy, c * dy - s * dx, cq * dx + sq * dy, cq * dy - sq * dx,
                         c * cq + s * sq, c * sq - s * cq, hl, hw, ql, qw)


@njit(cache=True)
def _steps(p: int, t0: int, t1: int, a: int, best: float, state: int, ego: EgoBoxes, agents: AgentBoxes,
           cfg: CollisionSettings, lb: np.ndarray):
    """Continue pair (plan ``p``, agent ``a``) over steps ``[t0, t1)`` from (``best``, ``state``).
    With ``cfg.ignore_rear_end`` the first-contact (rear-end) rule applies: a first contact with
    the agent's centre behind the ego's rear edge, within ``rear_lateral`` of the ego's axis and
    heading within ``rear_diff`` of the ego's ends the pair. Returns the new (best, state)."""
    exy, ecos, esin, ehead, hl, hw = ego.xy, ego.cos, ego.sin, ego.heading, ego.half_length, ego.half_width
    axy, acos, asin, ahead = agents.xy, agents.cos, agents.sin, agents.heading
    ql, qw, reach = agents.half_length[a], agents.half_width[a], agents.reach[a]
    logic, clip, slack = cfg.ignore_rear_end, cfg.clip, cfg.slack
    rear_diff, rear_lateral = cfg.rear_diff, cfg.rear_lateral
    if state == REAR_END or t1 <= t0:
        return best, state
    # lower bounds of every step, and the first possible contact
    k_min, lb_min = -1, math.inf
    for t in range(t0, t1):
        dx, dy = axy[a, t, 0] - exy[p, t, 0], axy[a, t, 1] - exy[p, t, 1]
        v = math.sqrt(dx * dx + dy * dy) - reach
        lb[t] = v
        if v < lb_min:
            lb_min, k_min = v, t
    end = t1
    if logic and state == NO_CONTACT and lb_min <= 0.0:
        # the first contact: the first step whose separating-axis value is <= 0 (exact there)
        for t in range(t0, t1):
            if lb[t] > 0.0:
                continue
            d = _relative_distance(exy[p, t, 0], exy[p, t, 1], ecos[p, t], esin[p, t], axy[a, t, 0], axy[a, t, 1],
                                   acos[a, t], asin[a, t], hl, hw, ql, qw)
            if d <= 0.0:
                c, s = ecos[p, t], esin[p, t]
                dx, dy = axy[a, t, 0] - exy[p, t, 0], axy[a, t, 1] - exy[p, t, 1]
                u, v = c * dx + s * dy, c * dy - s * dx
                if (u < -hl and abs(v) <= rear_lateral
                        and abs(wrap_angle_at(ahead[a, t] - ehead[p, t])) < rear_diff):
                    state, end = REAR_END, t  # from behind: only the steps before it count
                else:
                    state = CONTACT
                break
        if end < t1:  # the smallest lower bound before the contact
            lb_min, k_min = math.inf, -1
            for t in range(t0, end):
                if lb[t] < lb_min:
                    lb_min, k_min = lb[t], t
    # the plain minimum over [t0, end): the step of smallest lower bound first, then the others
    bound = min(best, clip)
    if k_min < 0 or lb_min > bound + slack:
        return best, state
    d = _relative_distance(exy[p, k_min, 0], exy[p, k_min, 1], ecos[p, k_min], esin[p, k_min], axy[a, k_min, 0],
                           axy[a, k_min, 1], acos[a, k_min], asin[a, k_min], hl, hw, ql, qw)
    best = min(best, d)
    bound = min(best, clip)
    for t in range(t0, end):
        if t == k_min or lb[t] > bound + slack:
            continue
        d = _relative_distance(exy[p, t, 0], exy[p, t, 1], ecos[p, t], esin[p, t], axy[a, t, 0], axy[a, t, 1],
                               acos[a, t], asin[a, t], hl, hw, ql, qw)
        if d < best:
            best = d
            bound = min(best, clip)
    return best, state


@njit(cache=True)
def collision_pairs(ego: EgoBoxes, agents: AgentBoxes, cfg: CollisionSettings) -> np.ndarray:
    """``[N, S]`` unclipped collision robustness (``inf``: at least ``cfg.clip``) of the plans
    ``ego`` against the agents ``agents``."""
    N, T = ego.xy.shape[0], ego.xy.shape[1]
    S, G = agents.xy.shape[0], ego.reps.shape[0]
    out = np.empty((N, S))
    lb = np.empty(T)
    g_best = np.empty(G)
    g_state = np.empty(G, np.int64)
    for a in range(S):
        for g in range(G):
            b, st = _steps(ego.reps[g], 0, ego.split, a, math.inf, NO_CONTACT, ego, agents, cfg, lb)
            g_best[g], g_state[g] = b, st
        for n in range(N):
            g = ego.group[n]
            b, st = _steps(n, ego.split, T, a, g_best[g], g_state[g], ego, agents, cfg, lb)
            out[n, a] = b
    return out


@njit(cache=True)
def box_distances(px: np.ndarray, py: np.ndarray, c: np.ndarray, s: np.ndarray, hl: np.ndarray, hw: np.ndarray,
                  qx: np.ndarray, qy: np.ndarray, cq: np.ndarray, sq: np.ndarray, ql: np.ndarray,
                  qw: np.ndarray) -> np.ndarray:
    """Elementwise exact signed distance of boxes A (centre, heading cosine/sine, half dims) and
    B (likewise), all arguments ``[M]``."""
    out = np.empty(px.shape[0])
    for i in range(px.shape[0]):
        out[i] = _relative_distance(px[i], py[i], c[i], s[i], qx[i], qy[i], cq[i], sq[i], hl[i], hw[i], ql[i], qw[i])
    return out
