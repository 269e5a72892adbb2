"""Calibration of P(Critical): a reliability diagram and a split-conformal Critical threshold.

**Conformal threshold.** A plan is flagged Critical when ``P(Critical) >= tau``. Calibration
uses one score per *scene* of the calibration split (a scene group: the scene and its K
failures), because the plans and failures of a scene are not exchangeable with one another,
while whole scenes drawn by the same generator are:

    s_j = min P(Critical) over the truly Critical plans of scene j (every failure, every valid plan),
          +inf for a scene without a Critical plan.

``tau >= s_j`` would miss a Critical plan of scene j; ``tau <= s_j`` catches them all. With the
calibration scores sorted ascending, ``tau`` is the ``k``-th smallest, ``k = floor(alpha (n + 1))``
(the ``ceil((n + 1)(1 - alpha))``-th largest: the ``(n + 1)(1 - alpha)`` quantile rule on
``-s``), and ``tau = 0`` (flag everything) when ``k = 0``, i.e. n < 1/alpha - 1.

**Guarantee** (finite-sample, split conformal): if the calibration scenes and a new test scene
are exchangeable (drawn i.i.d. from the same scene distribution, by the same generator and
failure injection, and scored by the same frozen model), then with probability at least
``1 - alpha`` over the calibration set and the test scene, *every* Critical plan of the test
scene is flagged (``P[s_test >= tau] >= 1 - alpha``; the test scene's ties with a calibration
score count as caught, since flagging is ``>=``). Hence the expected Critical recall of a
scene, and of a test split, is at least ``1 - alpha``. It says nothing about another scene
distribution (other logs, another generator config) and nothing about a single plan given its
scene.

``mode: scene_recall`` is the weaker, less conservative alternative (conformal risk control,
Angelopoulos et al. 2024): the loss of scene j is the share of its Critical plans missed,
``L_j(tau)``; the largest ``tau`` with ``(sum_j L_j(tau) + 1) / (n + 1) <= alpha`` makes the
expected per-scene miss rate of a new exchangeable scene at most ``alpha``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

MODES = ("all_critical", "scene_recall")


def scene_scores(p_critical: Sequence[np.ndarray], is_critical: Sequence[np.ndarray]) -> np.ndarray:
    """``[n]`` calibration score of each scene: the smallest P(Critical) of its truly Critical
    plans (``+inf`` when it has none). Inputs: one array per scene, over its plans."""
    out = np.full(len(p_critical), np.inf)
    for j, (p, c) in enumerate(zip(p_critical, is_critical)):
        c = np.asarray(c, bool)
        if c.any():
            out[j] = float(np.min(np.asarray(p, np.float64)[c]))
    return out


def conformal_rank(n: int, alpha: float) -> int:
    """``k = floor(alpha (n + 1))``: the threshold is the k-th smallest score (0: none usable)."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    return int(math.floor(alpha * (n + 1) + 1e-12))


def threshold_all_critical(scores: np.ndarray, alpha: float) -> float:
    """The split-conformal threshold of the module docstring from per-scene scores."""
    s = np.sort(np.asarray(scores, np.float64))
    k = conformal_rank(len(s), alpha)
    if k == 0:
        return 0.0
    return float(min(s[k - 1], 1.0))


def threshold_scene_recall(p_critical: Sequence[np.ndarray], is_critical: Sequence[np.ndarray], alpha: float) -> float:
    """Conformal risk control of the per-scene miss rate (module docstring)."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    n = len(p_critical)
    vals, weights = [], []
    for p, c in zip(p_critical, is_critical):
        c = np.asarray(c, bool)
        if c.any():
            v = np.asarray(p, np.float64)[c]
            vals.append(v)
            weights.append(np.full(len(v), 1.0 / len(v)))
    if 1.0 / (n + 1) > alpha:  # too few calibration scenes for any guarantee: flag everything
        return 0.0
    if not vals:
        return 1.0
    v, w = np.concatenate(vals), np.concatenate(weights)
    order = np.argsort(v, kind="stable")
    v, w = v[order], w[order]
    # sum_j L_j(tau) for tau just above v[i] is the weight of v[0..i]; tau = v[i] misses v[:i].
    missed_below = np.concatenate([[0.0], np.cumsum(w)[:-1]])
    ok = (missed_below + 1.0) / (n + 1) <= alpha + 1e-12
    i = int(np.flatnonzero(ok).max())  # ok is monotone: ok[0] holds since 1/(n+1) <= alpha
    return float(v[i])


@dataclass(frozen=True)
class ConformalThreshold:
    tau: float
    alpha: float
    mode: str
    calibration_scenes: int
    calibration_scenes_with_critical: int


def calibrate(p_critical: Sequence[np.ndarray], is_critical: Sequence[np.ndarray], alpha: float,
              mode: str = "all_critical") -> ConformalThreshold:
    """The threshold on P(Critical) from calibration scenes (one array pair per scene)."""
    if mode not in MODES:
        raise ValueError(f"conformal mode must be one of {MODES}, got {mode!r}")
    if mode == "all_critical":
        tau = threshold_all_critical(scene_scores(p_critical, is_critical), alpha)
    else:
        tau = threshold_scene_recall(p_critical, is_critical, alpha)
    with_c = sum(bool(np.asarray(c, bool).any()) for c in is_critical)
    return ConformalThreshold(tau=tau, alpha=alpha, mode=mode, calibration_scenes=len(p_critical),
                              calibration_scenes_with_critical=with_c)


def reliability(p: np.ndarray, hit: np.ndarray, bins: int = 10) -> dict[str, np.ndarray | float]:
    """Reliability diagram data of a probability ``p`` for the event ``hit``: per equal-width bin
    the mean predicted probability, the observed frequency and the count; plus the expected
    calibration error (count-weighted mean |observed - predicted|)."""
    p, hit = np.asarray(p, np.float64), np.asarray(hit, bool)
    edges = np.linspace(0.0, 1.0, bins + 1)
    b = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    count = np.bincount(b, minlength=bins).astype(float)
    mean_p = np.divide(np.bincount(b, p, bins), count, out=np.full(bins, np.nan), where=count > 0)
    freq = np.divide(np.bincount(b, hit.astype(float), bins), count, out=np.full(bins, np.nan), where=count > 0)
    ece = float(np.nansum(count * np.abs(freq - mean_p)) / max(count.sum(), 1.0))
    return {"edges": edges, "mean_predicted": mean_p, "observed": freq, "count": count, "ece": ece}
