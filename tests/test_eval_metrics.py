"""Evaluation metrics against scikit-learn (the oracle), and the scene bootstrap."""

import warnings

import numpy as np
import pytest
from sklearn.metrics import (accuracy_score, balanced_accuracy_score, f1_score, precision_score,
                             recall_score, roc_auc_score)

from sparq.models.intervals import (auroc, bootstrap_counts, classification_report, confusion,
                                      ratio_estimate, scores_from_confusion)

LABELS = [0, 1, 2]


def _random_labels(rng, n, p_true=(0.5, 0.2, 0.3), noise=0.3):
    y = rng.choice(3, size=n, p=p_true)
    pred = np.where(rng.random(n) < noise, rng.integers(0, 3, n), y)
    return y, pred


@pytest.mark.parametrize("seed", range(6))
def test_hard_metrics_equal_sklearn(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 400))
    p = (0.5, 0.2, 0.3) if seed % 3 else (0.7, 0.0, 0.3)  # a class absent from the truth
    y, pred = _random_labels(rng, n, p)
    m = scores_from_confusion(confusion(y, pred))
    kw = dict(labels=sorted(set(y.tolist())), zero_division=0)  # macro over the classes present in the truth
    assert m["f1_macro"] == pytest.approx(f1_score(y, pred, average="macro", **kw))
    assert m["precision_macro"] == pytest.approx(precision_score(y, pred, average="macro", **kw))
    assert m["recall_macro"] == pytest.approx(recall_score(y, pred, average="macro", **kw))
    assert m["accuracy"] == pytest.approx(accuracy_score(y, pred))
    with warnings.catch_warnings():  # sklearn warns when a predicted class is absent from the truth
        warnings.simplefilter("ignore")
        assert m["balanced_accuracy"] == pytest.approx(balanced_accuracy_score(y, pred))
    per = dict(labels=LABELS, average=None, zero_division=0)
    for i, c in enumerate(("safe", "risky", "critical")):
        assert m[f"f1_{c}"] == pytest.approx(f1_score(y, pred, **per)[i])
        assert m[f"precision_{c}"] == pytest.approx(precision_score(y, pred, **per)[i])
        assert m[f"recall_{c}"] == pytest.approx(recall_score(y, pred, **per)[i])


def test_weighted_confusion_equals_sklearn_sample_weight():
    rng = np.random.default_rng(3)
    y, pred = _random_labels(rng, 300)
    w = rng.integers(0, 4, 300).astype(float)
    m = scores_from_confusion(confusion(y, pred, w))
    assert m["f1_macro"] == pytest.approx(f1_score(y, pred, labels=LABELS, average="macro", sample_weight=w,
                                                   zero_division=0))
    assert m["accuracy"] == pytest.approx(accuracy_score(y, pred, sample_weight=w))


@pytest.mark.parametrize("seed", range(5))
def test_auroc_equals_sklearn_with_ties_and_weights(seed):
    rng = np.random.default_rng(seed)
    n = 500
    pos = rng.random(n) < 0.3
    score = np.round(pos * 0.4 + rng.random(n), 1)  # many ties
    w = rng.integers(0, 3, n).astype(float)
    assert auroc(score, pos) == pytest.approx(roc_auc_score(pos, score))
    assert auroc(score, pos, w) == pytest.approx(roc_auc_score(pos, score, sample_weight=w))


def test_auroc_is_nan_with_one_class_and_refuses_nan_scores():
    assert np.isnan(auroc(np.array([0.1, 0.5]), np.array([True, True])))
    with pytest.raises(ValueError, match="finite"):
        auroc(np.array([0.1, np.nan]), np.array([True, False]))


def test_confusion_refuses_bad_classes():
    with pytest.raises(ValueError, match="class indices"):
        confusion(np.array([0, 3]), np.array([0, 1]))


def test_bootstrap_resamples_scenes_with_all_their_plans():
    counts = bootstrap_counts(7, 50, seed=0)
    assert counts.shape == (50, 7) and np.all(counts.sum(1) == 7)
    # one replicate: the weighted metric is the metric of the scenes repeated by their counts
    rng = np.random.default_rng(0)
    scene = np.repeat(np.arange(7), 20)
    y, pred = _random_labels(rng, len(scene))
    c = counts[0]
    rows = np.concatenate([np.flatnonzero(scene == s) for s in range(7) for _ in range(int(c[s]))])
    want = f1_score(y[rows], pred[rows], labels=LABELS, average="macro", zero_division=0)
    got = scores_from_confusion(confusion(y, pred, c[scene]))["f1_macro"]
    assert got == pytest.approx(want)


def test_report_point_estimates_and_intervals():
    rng = np.random.default_rng(1)
    scene = np.repeat(np.arange(60), 30)
    y, pred = _random_labels(rng, len(scene))
    score = (y == 2) * 0.5 + rng.random(len(y))
    r = classification_report(y, pred, scene, score, replicates=300, auroc_replicates=50, seed=0)
    assert r["f1_macro"].value == pytest.approx(f1_score(y, pred, average="macro"))
    assert r["recall_critical"].value == pytest.approx(recall_score(y, pred, average=None)[2])
    assert r["auroc_critical"].value == pytest.approx(roc_auc_score(y == 2, score))
    for e in r.values():
        assert e.low <= e.value <= e.high
    # intervals shrink with more scenes of the same kind
    scene2 = np.repeat(np.arange(600), 30)
    y2, pred2 = _random_labels(rng, len(scene2))
    r2 = classification_report(y2, pred2, scene2, replicates=300, seed=0)
    assert r2["f1_macro"].high - r2["f1_macro"].low < r["f1_macro"].high - r["f1_macro"].low


def test_scene_bootstrap_is_wider_than_plan_bootstrap_for_correlated_plans():
    """Plans of a scene share their errors: resampling scenes must see that variance."""
    rng = np.random.default_rng(2)
    S, P = 80, 50
    scene = np.repeat(np.arange(S), P)
    y = rng.choice(3, size=S * P)
    bad_scene = rng.random(S) < 0.3  # whole scenes mislabelled
    pred = np.where(bad_scene[scene], (y + 1) % 3, y)
    by_scene = classification_report(y, pred, scene, replicates=400, seed=0)["accuracy"]
    by_plan = classification_report(y, pred, np.arange(S * P), replicates=400, seed=0)["accuracy"]
    assert (by_scene.high - by_scene.low) > 3 * (by_plan.high - by_plan.low)


def test_ratio_estimate():
    num = np.array([1, 0, 2, 1.0])
    den = np.array([1, 1, 2, 2.0])
    e = ratio_estimate(num, den, np.array([0, 0, 1, 2]), replicates=200)
    assert e.value == pytest.approx(4 / 6)
    assert 0 <= e.low <= e.value <= e.high <= 1
    assert np.isnan(ratio_estimate(np.zeros(2), np.zeros(2), np.array([0, 1])).value)


def test_macro_metrics_average_the_classes_present_and_intervals_contain_the_point():
    """A rare class (Risky in ~0.5 % of the plans, as among candidate plans) keeps every interval
    around its point estimate; an absent class is not averaged in as a 0."""
    rng = np.random.default_rng(7)
    S, per = 300, 20
    scene = np.repeat(np.arange(S), per)
    y = rng.choice(3, size=S * per, p=(0.6, 0.005, 0.395))
    pred = np.where(rng.random(len(y)) < 0.2, rng.integers(0, 3, len(y)), y)
    r = classification_report(y, pred, scene, rng.random(len(y)) + (y == 2), replicates=300, auroc_replicates=50)
    for k, e in r.items():
        if np.isfinite(e.value):
            assert e.low <= e.value <= e.high, (k, e)
    no_risky = y != 1
    m = scores_from_confusion(confusion(y[no_risky], pred[no_risky]))
    assert m["f1_macro"] == pytest.approx((m["f1_safe"] + m["f1_critical"]) / 2)
    assert m["recall_macro"] == pytest.approx(m["balanced_accuracy"])
