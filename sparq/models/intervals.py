"""Classification metrics (Table I) with bootstrap intervals over scenes: the evaluation's
tables and the test stage of training (``SceneIntervals``) share them.

Every metric is a function of a 3 x 3 confusion matrix (rows: true class, columns: predicted;
0 Safe, 1 Risky, 2 Critical), with scikit-learn's conventions (the tests use scikit-learn as the
oracle):

- ``precision_c = tp / (tp + fp)``, ``recall_c = tp / (tp + fn)``, ``f1_c = 2 tp / (2 tp + fp + fn)``,
  0 where the denominator is 0 (``zero_division=0``); the macro versions average the classes
  *present in the truth of the population* (``labels=`` those classes, ``average="macro"``): a
  class that does not occur (no Risky candidate plan, say) is not averaged in as a 0. The
  population's class set is fixed for its bootstrap replicates too; a replicate that draws no
  plan of one of them has no macro value and is left out of the interval (otherwise a rare
  class's absence from a replicate would pull its macro value far from the point estimate).
- ``balanced_accuracy``: the mean recall over the classes that occur in the truth (what the paper
  calls "accuracy"; ``sklearn.metrics.balanced_accuracy_score``), the macro recall above;
  ``accuracy``: plain accuracy.
- ``auroc_critical``: the area under the ROC curve of a Critical score (higher = more critical)
  against "truly Critical", ties counted one half (``roc_auc_score``).

The plans of one scene are correlated (same map, same agents, K failures of one scene), so the
95 % intervals resample *scenes*: a replicate draws S of the S scenes with replacement and
counts each drawn scene's plans as many times as it was drawn. Per-scene confusion matrices make
a replicate a weighted sum (``[B, S] @ [S, 9]``); the AUROC replicates re-weight one sorted
score vector. Intervals are percentile intervals.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from sparq.planning.reward import CLASS_NAMES, CRITICAL, NUM_CLASSES


def _div(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """``num / den`` with 0 where ``den`` is 0 (scikit-learn's ``zero_division=0``)."""
    num, den = np.asarray(num, np.float64), np.asarray(den, np.float64)
    return np.divide(num, den, out=np.zeros(np.broadcast(num, den).shape), where=den > 0)


def confusion(y_true: np.ndarray, y_pred: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The ``[3, 3]`` (weighted) confusion matrix, rows true, columns predicted."""
    y_true, y_pred = np.asarray(y_true, np.int64), np.asarray(y_pred, np.int64)
    if y_true.shape != y_pred.shape:
        raise ValueError(f"y_true and y_pred differ in shape: {y_true.shape} vs {y_pred.shape}")
    bad = (y_true < 0) | (y_true >= NUM_CLASSES) | (y_pred < 0) | (y_pred >= NUM_CLASSES)
    if bad.any():
        raise ValueError(f"class indices must be in 0..{NUM_CLASSES - 1}; got "
                         f"{np.unique(np.concatenate([y_true[bad], y_pred[bad]]))[:5]}")
    flat = np.bincount(y_true * NUM_CLASSES + y_pred, weights=weights, minlength=NUM_CLASSES**2)
    return flat.reshape(NUM_CLASSES, NUM_CLASSES).astype(np.float64)


def scores_from_confusion(cm: np.ndarray, classes: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Every hard-label metric of confusion matrices ``[..., 3, 3]`` (arrays of shape ``[...]``),
    plus per-class ``precision_{c}``, ``recall_{c}``, ``f1_{c}``. The macro averages run over
    ``classes`` (a ``[3]`` bool mask; default: the classes present in each matrix's truth); a
    matrix in which one of ``classes`` has no true plan gets NaN macro values."""
    cm = np.asarray(cm, np.float64)
    tp = np.diagonal(cm, axis1=-2, axis2=-1)
    support, predicted = cm.sum(-1), cm.sum(-2)
    fp, fn = predicted - tp, support - tp
    precision, recall, f1 = _div(tp, predicted), _div(tp, support), _div(2 * tp, 2 * tp + fp + fn)
    present = support > 0
    over = present if classes is None else np.broadcast_to(np.asarray(classes, bool), present.shape)
    n_over = over.sum(-1)
    undefined = (over & ~present).any(-1) | (n_over == 0)

    def macro(x: np.ndarray) -> np.ndarray:
        return np.where(undefined, np.nan, _div((x * over).sum(-1), n_over))

    out = {
        "f1_macro": macro(f1),
        "precision_macro": macro(precision),
        "recall_macro": macro(recall),
        "balanced_accuracy": macro(recall),
        "accuracy": _div(tp.sum(-1), cm.sum((-2, -1))),
    }
    for i, c in enumerate(CLASS_NAMES):
        out[f"precision_{c}"], out[f"recall_{c}"], out[f"f1_{c}"] = precision[..., i], recall[..., i], f1[..., i]
    return out


@dataclass(frozen=True)
class _SortedScores:
    """Scores sorted descending and cut into tie groups, for fast weighted AUROC replicates."""

    order: np.ndarray      # [M] permutation sorting scores descending
    starts: np.ndarray     # [G] start of each tie group in the sorted order
    positive: np.ndarray   # [M] bool, sorted


def _sort_scores(score: np.ndarray, positive: np.ndarray) -> _SortedScores:
    score = np.asarray(score, np.float64)
    if not np.all(np.isfinite(score)):
        raise ValueError(f"scores must be finite; {int((~np.isfinite(score)).sum())} are not")
    order = np.argsort(-score, kind="stable")
    s = score[order]
    starts = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])
    return _SortedScores(order, starts, np.asarray(positive, bool)[order])


def _auroc_sorted(ss: _SortedScores, weights: np.ndarray | None) -> float:
    w = np.ones(len(ss.order)) if weights is None else np.asarray(weights, np.float64)[ss.order]
    pos = np.add.reduceat(w * ss.positive, ss.starts) if len(w) else np.zeros(0)
    neg = np.add.reduceat(w * ~ss.positive, ss.starts) if len(w) else np.zeros(0)
    P, N = pos.sum(), neg.sum()
    if P <= 0 or N <= 0:
        return float("nan")
    above = np.cumsum(pos) - pos  # positive weight strictly above each tie group
    return float((neg * (above + 0.5 * pos)).sum() / (P * N))


def auroc(score: np.ndarray, positive: np.ndarray, weights: np.ndarray | None = None) -> float:
    """Weighted area under the ROC curve of ``score`` for the ``positive`` class (NaN when either
    class is absent); ties count one half, as in ``sklearn.metrics.roc_auc_score``."""
    return _auroc_sorted(_sort_scores(score, positive), weights)


@dataclass(frozen=True)
class Estimate:
    """A point estimate with a bootstrap interval and the sample it rests on."""

    value: float
    low: float
    high: float

    def as_dict(self) -> dict[str, float]:
        return {"value": self.value, "low": self.low, "high": self.high}


def cluster_codes(cluster: np.ndarray) -> tuple[np.ndarray, int]:
    """Integer codes 0..S-1 of cluster labels (scene keys, log ids) and S."""
    _, codes = np.unique(np.asarray(cluster), return_inverse=True)
    return codes.astype(np.int64), int(codes.max() + 1) if len(codes) else 0


def bootstrap_counts(num_clusters: int, replicates: int, seed: int) -> np.ndarray:
    """``[B, S]`` how often each of S clusters is drawn in each of B resamples (with replacement)."""
    rng = np.random.default_rng(seed)
    if num_clusters == 0:
        return np.zeros((replicates, 0))
    return rng.multinomial(num_clusters, np.full(num_clusters, 1.0 / num_clusters), size=replicates).astype(np.float64)


def _interval(values: np.ndarray, confidence: float) -> tuple[float, float]:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return float("nan"), float("nan")
    a = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(v, [a, 1.0 - a])
    return float(lo), float(hi)


def confusion_report(per_cluster: np.ndarray, *, replicates: int = 1000, confidence: float = 0.95,
                     seed: int = 0) -> dict[str, Estimate]:
    """Every hard-label metric of per-cluster confusion counts ``[S, 3, 3]`` (or ``[S, 9]``,
    row-major: true class, then predicted) with intervals over the S clusters."""
    per_cluster = np.asarray(per_cluster, np.float64).reshape(-1, NUM_CLASSES**2)
    counts = bootstrap_counts(len(per_cluster), replicates, seed)
    total = per_cluster.sum(0).reshape(NUM_CLASSES, NUM_CLASSES)
    classes = total.sum(-1) > 0  # the population's classes, the same for every replicate
    point = scores_from_confusion(total, classes)
    reps = scores_from_confusion((counts @ per_cluster).reshape(-1, NUM_CLASSES, NUM_CLASSES), classes)
    return {k: Estimate(float(point[k]), *_interval(reps[k], confidence)) for k in point}


def classification_report(y_true: np.ndarray, y_pred: np.ndarray, cluster: np.ndarray,
                          critical_score: np.ndarray | None = None, *, replicates: int = 1000,
                          auroc_replicates: int = 200, confidence: float = 0.95,
                          seed: int = 0) -> dict[str, Estimate]:
    """Every Table I metric of one method on one population of plans, with intervals over
    clusters (``cluster[i]``: the scene, or the log, plan i belongs to).

    ``critical_score`` (optional, higher = more critical) adds ``auroc_critical``. The point
    estimate is the metric of the whole sample; ``replicates`` resamples of the clusters give
    the interval (``auroc_replicates`` for the AUROC, which costs a pass over the plans each).
    """
    y_true, y_pred = np.asarray(y_true, np.int64), np.asarray(y_pred, np.int64)
    codes, S = cluster_codes(cluster)
    if len(codes) != len(y_true):
        raise ValueError(f"cluster has {len(codes)} entries for {len(y_true)} plans")
    per_cluster = np.zeros((S, NUM_CLASSES**2))
    if len(y_true):
        confusion(y_true, y_pred)  # validates shapes and class indices
        np.add.at(per_cluster, (codes, y_true * NUM_CLASSES + y_pred), 1.0)
    out = confusion_report(per_cluster, replicates=replicates, confidence=confidence, seed=seed)
    if critical_score is not None:
        ss = _sort_scores(critical_score, y_true == CRITICAL)
        value = _auroc_sorted(ss, None)
        c2 = bootstrap_counts(S, auroc_replicates, seed + 1)
        reps_auc = np.array([_auroc_sorted(ss, c[codes]) for c in c2])
        out["auroc_critical"] = Estimate(value, *_interval(reps_auc, confidence))
    return out


def ratio_estimate(numerator: np.ndarray, denominator: np.ndarray, cluster: np.ndarray, *,
                   replicates: int = 1000, confidence: float = 0.95, seed: int = 0) -> Estimate:
    """``sum(numerator) / sum(denominator)`` with a cluster-bootstrap interval (shares such as
    "unsafe candidates flagged / unsafe candidates"); NaN when the denominator sums to 0."""
    num, den = np.asarray(numerator, np.float64), np.asarray(denominator, np.float64)
    codes, S = cluster_codes(cluster)
    n_c, d_c = np.bincount(codes, num, S), np.bincount(codes, den, S)
    value = float(n_c.sum() / d_c.sum()) if d_c.sum() > 0 else float("nan")
    counts = bootstrap_counts(S, replicates, seed)
    dd = counts @ d_c
    reps = np.where(dd > 0, (counts @ n_c) / np.where(dd > 0, dd, 1.0), np.nan)
    return Estimate(value, *_interval(reps, confidence))


def estimates_to_dict(est: Mapping[str, Estimate]) -> dict[str, dict[str, float]]:
    return {k: v.as_dict() for k, v in est.items()}
