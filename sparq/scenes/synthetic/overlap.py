"""Oriented-box overlap (separating-axis test), vectorised over all pairs of boxes."""

from __future__ import annotations

import numpy as np


def box_overlaps(x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: np.ndarray,
                 width: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """``[N, N]`` bool: boxes ``i`` and ``j`` (centre, heading, length, width, each inflated by
    ``margin`` on every side) overlap. The diagonal is False.

    Two convex boxes are disjoint iff their projections are disjoint on one of the four edge
    normals (two per box); the projection radius of a box on a unit axis ``a`` is
    ``l/2 |u.a| + w/2 |v.a|`` with ``u, v`` its own axes.
    """
    hl, hw = length / 2 + margin, width / 2 + margin
    c, s = np.cos(heading), np.sin(heading)
    dx, dy = x[None, :] - x[:, None], y[None, :] - y[:, None]  # [i, j] = centre_j - centre_i
    dh = heading[None, :] - heading[:, None]
    ac, as_ = np.abs(np.cos(dh)), np.abs(np.sin(dh))
    hli, hwi, hlj, hwj = hl[:, None], hw[:, None], hl[None, :], hw[None, :]
    # Axes of box i: u_i = (c_i, s_i), v_i = (-s_i, c_i); axes of box j likewise.
    sep_ui = np.abs(dx * c[:, None] + dy * s[:, None]) >= hli + hlj * ac + hwj * as_
    sep_vi = np.abs(-dx * s[:, None] + dy * c[:, None]) >= hwi + hlj * as_ + hwj * ac
    sep_uj = np.abs(dx * c[None, :] + dy * s[None, :]) >= hlj + hli * ac + hwi * as_
    sep_vj = np.abs(-dx * s[None, :] + dy * c[None, :]) >= hwj + hli * as_ + hwi * ac
    out = ~(sep_ui | sep_vi | sep_uj | sep_vj)
    np.fill_diagonal(out, False)
    return out


def keep_non_overlapping(overlaps: np.ndarray, priority: np.ndarray) -> np.ndarray:
    """``[N]`` bool: greedily keep boxes in order of ``priority`` (lower first, ties by index),
    dropping each box that overlaps one already kept."""
    keep = np.ones(len(priority), bool)
    involved = np.flatnonzero(overlaps.any(axis=1))
    if len(involved) == 0:
        return keep
    order = involved[np.lexsort((involved, priority[involved]))]
    keep[involved] = False
    kept_involved: list[int] = []
    for i in order:
        if not overlaps[i, kept_involved].any():
            kept_involved.append(int(i))
    keep[kept_involved] = True
    return keep
