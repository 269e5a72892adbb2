"""Bootstrap intervals with known answers (issue 30).

Two properties every interval the evaluation tables print must have, checked on data whose
answer is known in advance (the other interval tests only check ``low <= value <= high``):

- **Coverage.** On a known distribution, a nominal 95 % interval covers the true value in
  about 95 % of simulated data sets, a 90 % one in about 90 % (fast tests: within 2.5 points;
  the slow one: within 2 points, 93-97 %, for each interval). A 90 % interval reported as 95 %
  (the confidence ignored, the wrong quantiles) covers 90 % and fails. The widths are also
  checked where the answer has a closed form (a binomial share: the normal quantile), and the
  AUROC interval against an independent scene bootstrap.
- **Clustering.** When every plan of a scene is identical (perfect correlation inside a scene),
  resampling scenes sees S independent units while resampling plans sees S x P: the scene
  interval is wider than the plan interval by sqrt(P). Resampling plans (or samples) instead of
  scenes gives the factor 1 and fails. The table intervals (Table I incl. AUROC, the safety
  filter, plan repair, the conformal threshold's shares) are checked through the functions the
  evaluation calls, comparing ``cluster=scene`` with ``cluster=log`` where each sample is its own
  log: a scene holds K identical samples, so the factor is sqrt(K).

The simulations are sized to run in seconds; ``@pytest.mark.slow`` repeats them with more
simulated data sets and the per-metric 93-97 % band.
"""

from __future__ import annotations

import numpy as np
import pytest
from omegaconf import OmegaConf
from scipy.stats import norm

from sparq.evaluation.methods import MethodOutput
from sparq.evaluation.run import Collection, conformal_metrics, method_metrics
from sparq.evaluation.samples import SampleRecord
from sparq.evaluation.tables import TABLE1_COLUMNS
from sparq.models.intervals import classification_report, ratio_estimate

S_, C_ = 0, 2  # Safe, Critical
TABLE1_KEYS = [k for k, _ in TABLE1_COLUMNS]  # every Table I cell, AUROC included


def width(e) -> float:
    e = e if isinstance(e, dict) else e.as_dict()
    return e["high"] - e["low"]


# ---- coverage by simulation -----------------------------------------------------------------
def _clustered_bernoulli(rng, datasets: int, scenes: int, plans: int) -> np.ndarray:
    """``[M, S * P]``: scene s has a rate q_s ~ Beta(3, 7) (mean 0.3), its plans are Bernoulli(q_s)."""
    q = rng.beta(3.0, 7.0, size=(datasets, scenes, 1))
    return (rng.random((datasets, scenes, plans)) < q).reshape(datasets, -1).astype(np.float64)


def ratio_coverage(confidence: float, datasets: int, scenes: int = 80, plans: int = 3,
                   replicates: int = 200, seed: int = 11) -> float:
    rng = np.random.default_rng(seed)
    x = _clustered_bernoulli(rng, datasets, scenes, plans)
    cluster = np.repeat(np.arange(scenes), plans)
    ones = np.ones(scenes * plans)
    hit = 0
    for m in range(datasets):
        e = ratio_estimate(x[m], ones, cluster, replicates=replicates, confidence=confidence, seed=m)
        hit += e.low <= 0.3 <= e.high
    return hit / datasets


MU, SIGMA_SCENE = 0.5, 0.5  # Critical plans score MU higher; every scene shifts its scores by N(0, SIGMA_SCENE)
TRUE = {"accuracy": 0.75, "recall_critical": 0.75,  # errors: 1 - E[Beta(2, 6)] = 0.75, independent of the class
        "auroc_critical": float(norm.cdf(MU / np.sqrt(2.0 + 2.0 * SIGMA_SCENE**2)))}


def classification_coverage(confidence: float, datasets: int, scenes: int = 200, plans: int = 2,
                            replicates: int = 300, auroc_replicates: int = 200, seed: int = 12) -> dict[str, float]:
    """Coverage of the accuracy, the Critical recall and the AUROC intervals; true values in TRUE.

    Each scene has an error rate e_s ~ Beta(2, 6) (a wrong prediction is one of the two other
    classes) and a score shift u_s ~ N(0, SIGMA_SCENE); a plan's class is drawn 0.4 / 0.3 / 0.3
    and its Critical score is N(MU [Critical] + u_s, 1). Across scenes a Critical and a
    non-Critical score differ by N(MU, 2 + 2 SIGMA_SCENE^2): the AUROC is Phi(MU / sqrt(...)).
    """
    rng = np.random.default_rng(seed)
    n = scenes * plans
    cluster = np.repeat(np.arange(scenes), plans)
    hits = dict.fromkeys(TRUE, 0)
    for m in range(datasets):
        err = np.repeat(rng.beta(2.0, 6.0, scenes), plans)
        shift = np.repeat(rng.normal(0.0, SIGMA_SCENE, scenes), plans)
        y = rng.choice(3, size=n, p=[0.4, 0.3, 0.3])
        pred = np.where(rng.random(n) < err, (y + 1 + rng.integers(0, 2, n)) % 3, y)
        score = rng.normal(size=n) + MU * (y == C_) + shift
        r = classification_report(y, pred, cluster, score, replicates=replicates,
                                  auroc_replicates=auroc_replicates, confidence=confidence, seed=m)
        for k, v in TRUE.items():
            hits[k] += r[k].low <= v <= r[k].high
    return {k: h / datasets for k, h in hits.items()}


BANDS = [(0.95, (0.93, 0.97)), (0.90, (0.88, 0.92))]  # the heavy test's bands: nominal +- 2 points
FAST_BANDS = [(0.95, (0.925, 0.975)), (0.90, (0.875, 0.925))]  # +- 2.5 points: >= 4 Monte Carlo errors from the
# other level, so a 90 % interval reported as 95 % (or a 95 % one as 90 %) still fails


@pytest.mark.parametrize("confidence,band", FAST_BANDS)
def test_ratio_interval_covers_at_the_nominal_rate(confidence, band):
    """2500 data sets of 80 correlated scenes (200 replicates each): the coverage's Monte Carlo
    error is ~0.5 point (~0.6 at 90 %)."""
    cov = ratio_coverage(confidence, datasets=2500)
    assert band[0] <= cov <= band[1], f"nominal {confidence:.0%} ratio interval covered {cov:.1%}"


@pytest.mark.parametrize("confidence,band", FAST_BANDS)
def test_classification_intervals_cover_at_the_nominal_rate(confidence, band):
    """Fast: 400 data sets; the mean coverage of the three intervals in the band, each at most 3.5
    points outside it (one metric's Monte Carlo error is ~1.1 points here; the slow test below
    holds each metric to the strict band)."""
    cov = classification_coverage(confidence, datasets=400)
    mean = float(np.mean(list(cov.values())))
    assert band[0] <= mean <= band[1], f"nominal {confidence:.0%}: mean coverage {mean:.1%} ({cov})"
    for k, c in cov.items():
        assert band[0] - 0.035 <= c <= band[1] + 0.035, f"nominal {confidence:.0%} {k} interval covered {c:.1%}"


@pytest.mark.slow
@pytest.mark.parametrize("confidence,band", BANDS)
def test_interval_coverage_heavy(confidence, band):
    cov = classification_coverage(confidence, datasets=3000, replicates=1000, auroc_replicates=500, seed=13)
    cov["ratio"] = ratio_coverage(confidence, datasets=8000, scenes=100, replicates=1000, seed=14)
    for k, c in cov.items():
        assert band[0] <= c <= band[1], f"nominal {confidence:.0%} {k} interval covered {c:.1%}"


@pytest.mark.parametrize("confidence", [0.95, 0.90])
def test_auroc_interval_is_the_percentile_interval_of_the_scene_bootstrap(confidence):
    """The AUROC interval against an independent implementation: scenes drawn with replacement
    (own random numbers), each replicate's AUROC from the full positive x negative comparison
    matrix with the drawn counts as weights, then the percentile interval. 20000 replicates on
    each side: the ends agree within 4 % of the width (the Monte Carlo error is ~0.8 %); a 90 %
    interval in place of a 95 % one moves each end by 8 %, resampling plans by ~5 %."""
    rng = np.random.default_rng(3)
    S, P, B = 120, 3, 20000
    scene = np.repeat(np.arange(S), P)
    y = rng.choice(3, size=S * P, p=[0.4, 0.3, 0.3])
    # a scene's Critical plans stand out by its own margin (0.8 on average): the plans of a scene
    # are correlated, so resampling plans would give a narrower interval
    score = rng.normal(size=S * P) + (y == C_) * np.repeat(rng.normal(0.8, 1.0, S), P)
    got = classification_report(y, y, scene, score, replicates=10, auroc_replicates=B, confidence=confidence,
                                seed=0)["auroc_critical"]
    pos = y == C_
    h = (score[pos][:, None] > score[~pos][None, :]) + 0.5 * (score[pos][:, None] == score[~pos][None, :])
    counts = np.random.default_rng(99).multinomial(S, np.full(S, 1.0 / S), size=B).astype(float)
    wp, wn = counts[:, scene[pos]], counts[:, scene[~pos]]
    reps = np.einsum("bi,ij,bj->b", wp, h, wn) / (wp.sum(1) * wn.sum(1))
    a = (1.0 - confidence) / 2.0
    low, high = np.quantile(reps, [a, 1.0 - a])
    assert got.value == pytest.approx(h.mean())
    tol = 0.04 * (high - low)
    assert abs(got.low - low) < tol and abs(got.high - high) < tol, (
        f"{confidence:.0%} AUROC interval [{got.low:.4f}, {got.high:.4f}], scene bootstrap [{low:.4f}, {high:.4f}]")


@pytest.mark.parametrize("confidence", [0.95, 0.90, 0.80])
def test_interval_width_is_the_normal_quantile_of_a_binomial(confidence):
    """400 independent scenes, 120 of them 'hits': every bootstrap replicate is a binomial share,
    so the interval is p +- z sd with sd = sqrt(p (1 - p) / 400), z the normal quantile."""
    S = 400
    hit = np.zeros(S)
    hit[:120] = 1.0
    z = norm.ppf(0.5 + confidence / 2.0)
    want = 2.0 * z * np.sqrt(0.3 * 0.7 / S)
    e = ratio_estimate(hit, np.ones(S), np.arange(S), replicates=4000, confidence=confidence, seed=0)
    assert width(e) == pytest.approx(want, rel=0.06), (
        f"{confidence:.0%} ratio interval {width(e):.4f} wide, 2 z sd = {want:.4f}")
    # the same share as the Critical recall of a classification report (the confusion-matrix path)
    y = np.full(S, C_)
    pred = np.where(hit > 0, C_, S_)
    r = classification_report(y, pred, np.arange(S), replicates=4000, confidence=confidence, seed=0)
    for key in ("recall_critical", "accuracy"):
        assert r[key].value == pytest.approx(0.3)
        assert width(r[key]) == pytest.approx(want, rel=0.06), (
            f"{confidence:.0%} {key} interval {width(r[key]):.4f} wide, 2 z sd = {want:.4f}")


# ---- clustering: scenes whose plans are identical ------------------------------------------
def _scene_level_data(rng, S: int):
    """One class, prediction and Critical score per scene (every metric well inside (0, 1))."""
    y = rng.choice(3, size=S, p=[0.4, 0.3, 0.3])
    pred = np.where(rng.random(S) < 0.3, (y + 1 + rng.integers(0, 2, S)) % 3, y)
    score = rng.normal(size=S) + 1.2 * (y == C_)
    return y, pred, score


def test_classification_report_scene_interval_is_sqrt_plans_wider_than_plan_interval():
    rng = np.random.default_rng(5)
    S, P = 150, 9
    y, pred, score = (np.repeat(a, P) for a in _scene_level_data(rng, S))
    kw = dict(replicates=3000, auroc_replicates=1500, seed=0)
    by_scene = classification_report(y, pred, np.repeat(np.arange(S), P), score, **kw)
    by_plan = classification_report(y, pred, np.arange(S * P), score, **kw)
    for key in TABLE1_KEYS:
        ratio = width(by_scene[key]) / width(by_plan[key])
        assert ratio == pytest.approx(np.sqrt(P), rel=0.2), (
            f"{key}: the scene interval is {ratio:.2f} x the plan interval, not sqrt({P}) = {np.sqrt(P):.0f}")


def test_ratio_estimate_scene_interval_is_sqrt_plans_wider():
    rng = np.random.default_rng(6)
    S, P = 200, 9
    num = np.repeat((rng.random(S) < 0.3).astype(float), P)
    den = np.ones(S * P)
    kw = dict(replicates=3000, seed=0)
    ratio = width(ratio_estimate(num, den, np.repeat(np.arange(S), P), **kw)) / width(
        ratio_estimate(num, den, np.arange(S * P), **kw))
    assert ratio == pytest.approx(np.sqrt(P), rel=0.15)


K_SAMPLES = 9  # identical samples (failures) per scene


def _correlated_collection(seed: int, scenes: int, k: int = K_SAMPLES, n: int = 6):
    """A Collection of ``scenes`` scenes of ``k`` identical branch-2 samples each (each sample its
    own log), with two methods: a noisy classifier with a score, and 'Always Critical' without
    one. Inside a sample the plans differ (classes, ranking, progress), so every share the tables
    print is well inside (0, 1)."""
    rng = np.random.default_rng(seed)

    class M:
        name, timed = "noisy", False

    class A:
        name, timed = "Always Critical", False

    col = Collection([M(), A()])
    for s in range(scenes):
        cls = rng.choice(3, size=n, p=[0.45, 0.25, 0.3]).astype(np.int8)
        mask = np.ones(n, bool)
        mask[-1] = rng.random() < 0.7
        cand = int(rng.integers(0, n - 1))
        pred = np.where(rng.random(n) < 0.3, (cls + 1 + rng.integers(0, 2, n)) % 3, cls).astype(np.int64)
        score = np.clip(0.5 * (cls == C_) + 0.25 + rng.normal(0.0, 0.2, n), 0.0, 1.0)
        reward, progress = rng.normal(size=n), rng.uniform(20.0, 60.0, n)
        for j in range(k):
            col.records.append(SampleRecord(key=f"s{s}/{j}", scene_key=f"s{s}", log_id=f"log{s}.{j}", branch=2,
                                            candidate=cand, mask=mask, cls=cls, reward_perceived=reward,
                                            progress=progress))
            col.outputs["noisy"].append(MethodOutput(classes=pred, critical_score=score))
            col.outputs["Always Critical"].append(MethodOutput(classes=np.full(n, C_, np.int64)))
            for name in col.seconds:
                col.seconds[name].append(1e-3)
    return col


def _cfg(cluster: str, replicates: int = 1000):
    return OmegaConf.create({"metrics": {"replicates": replicates, "auroc_replicates": 500, "confidence": 0.95,
                                         "seed": 0, "cluster": cluster},
                             "runtime": {"warmup": 0}, "data": {"calibration_split": "val"},
                             "conformal": {"alpha": 0.2, "mode": "all_critical"}})


def _intervals(metrics: dict, prefix: str = "") -> dict[str, dict]:
    """Every {value, low, high} entry of a nested result, by its path."""
    out = {}
    for k, v in metrics.items():
        if isinstance(v, dict) and {"value", "low", "high"} <= set(v):
            out[prefix + k] = v
        elif isinstance(v, dict):
            out.update(_intervals(v, f"{prefix}{k}."))
    return out


@pytest.fixture(scope="module")
def scene_vs_log():
    """method_metrics and conformal_metrics of one correlated collection, intervals over scenes
    and over logs (= samples)."""
    col = _correlated_collection(7, scenes=120)
    calib = _correlated_collection(8, scenes=30, k=1)
    out = {}
    for cluster in ("scene", "log"):
        m = method_metrics(col, _cfg(cluster))
        m["conformal"] = conformal_metrics(col, calib, "noisy", _cfg(cluster))["test"]
        out[cluster] = m
    return out


def _check_sqrt_k(by_scene: dict, by_log: dict, keys: list[str]) -> None:
    assert keys, "no interval found"
    bad = []
    for key in keys:
        a, b = by_scene[key], by_log[key]
        assert a["value"] == pytest.approx(b["value"]), key  # the point estimate does not depend on the clusters
        ratio = width(a) / width(b) if width(b) > 0 else float("inf")
        if not np.sqrt(K_SAMPLES) / 1.2 <= ratio <= np.sqrt(K_SAMPLES) * 1.2:
            bad.append(f"{key}: {ratio:.2f}")
    assert not bad, (f"scene interval / per-sample interval should be sqrt({K_SAMPLES}) = {np.sqrt(K_SAMPLES):.0f} "
                     f"(the samples of a scene are identical); got {', '.join(bad)}")


def test_table1_intervals_resample_scenes(scene_vs_log):
    by_scene, by_log = (_intervals(scene_vs_log[c]["noisy"]) for c in ("scene", "log"))
    keys = [f"{pop}.{k}" for pop in ("all_plans", "candidates") for k in TABLE1_KEYS]
    _check_sqrt_k(by_scene, by_log, keys)


def test_safety_filter_intervals_resample_scenes(scene_vs_log):
    for name in ("noisy", "Always Critical"):
        f_scene, f_log = (scene_vs_log[c][name]["safety_filter"] for c in ("scene", "log"))
        assert f_scene["samples"] == 120 * K_SAMPLES and f_scene["scenes"] == 120
        keys = ["candidates", "all_plans", "false_alarm_candidates", "false_alarm_all_plans"]
        if name == "Always Critical":  # flags everything: every share is 1, its interval [1, 1]
            assert all(f_scene[k]["low"] == f_scene[k]["high"] == 1.0 for k in keys)
            continue
        _check_sqrt_k(f_scene, f_log, keys)


def test_plan_repair_intervals_resample_scenes(scene_vs_log):
    for name in ("noisy", "Always Critical"):
        r_scene, r_log = (scene_vs_log[c][name]["plan_repair"] for c in ("scene", "log"))
        keys = [k for k, v in _intervals(r_scene).items() if k == "progress_lost_m" or 0.0 < v["value"] < 1.0]
        printed = {"true_safe", "true_risky", "true_critical", "progress_lost_m"}  # the table's intervals
        assert printed <= set(keys), f"{name}: {sorted(printed - set(keys))} degenerate in the test data"
        _check_sqrt_k(r_scene, r_log, keys)


def test_conformal_intervals_resample_scenes(scene_vs_log):
    c_scene, c_log = (_intervals(scene_vs_log[c]["conformal"]) for c in ("scene", "log"))
    keys = [f"{pop}.{k}" for pop in ("all_plans", "candidates")
            for k in ("recall_critical", "precision_critical", "flagged")]
    _check_sqrt_k(c_scene, c_log, keys)
    # the share of scenes with every Critical plan caught is over scenes whatever the setting
    assert c_scene["scenes_all_caught"] == c_log["scenes_all_caught"]
